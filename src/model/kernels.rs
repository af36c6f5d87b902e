//! CPU kernels for the model's hot spots: GELU (tanh form) and the last-dim softmax as
//! branch-free loops over contiguous f32 that the compiler vectorizes, split across threads
//! (candle's own ops call libm `tanhf`/`expf` per element, which dominated prefill and
//! sampling time), and the expert's attention over the shared prefix fused per block of
//! query rows ([`prefix_attention`]). Other devices and dtypes use candle's ops.
//!
//! Accuracy: `exp` below is a Cephes-style range reduction with a degree-6 polynomial
//! (about 1 ulp on the reduced range); GELU uses the identity
//! `0.5 * (1 + tanh(z)) = 1 / (1 + exp(-2z))`. Both stay within ~1e-7 relative of libm,
//! far inside the 1e-4 parity budget (the golden tests check it end to end).

use std::cell::RefCell;

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Storage, Tensor};
use rayon::prelude::*;

/// e^x for f32, branch-free (x clamped to the finite range).
#[inline(always)]
fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // Round to nearest with the 1.5 * 2^23 trick: `f32::round` is a libm call on baseline
    // x86-64 and would stop the loop from vectorizing.
    const MAGIC: f32 = 12_582_912.0;
    let x = x.clamp(-87.336_54, 88.376_26);
    let t = x * LOG2E + MAGIC;
    let n = t - MAGIC;
    let r = x - n * LN2_HI - n * LN2_LO;
    // e^r on [-ln2/2, ln2/2] (Cephes expf coefficients).
    let p = 1.987_569_1e-4f32;
    let p = p * r + 1.398_199_9e-3;
    let p = p * r + 8.333_452e-3;
    let p = p * r + 4.166_579_6e-2;
    let p = p * r + 1.666_666_5e-1;
    let p = p * r + 0.5;
    let y = p * r * r + r + 1.0;
    // 2^n through the exponent bits; n is in [-126, 127] after the clamp. The integer n is
    // read from t's mantissa bits (t - MAGIC is exact, |n| < 2^22, one ulp of t is 1):
    // `n as i32` gives the same value, but Rust's saturating float->int cast kept the
    // loops from vectorizing (one lane at a time with NaN checks).
    let ni = t.to_bits().wrapping_sub(MAGIC.to_bits()) as i32;
    let bits = (ni.wrapping_add(127) as u32) << 23;
    y * f32::from_bits(bits)
}

const CHUNK: usize = 16 * 1024;

#[inline(always)]
fn gelu1(v: f32) -> f32 {
    const K: f32 = 0.797_884_6; // sqrt(2/pi)
    let z = K * (v + 0.044_715 * v * v * v);
    v / (1.0 + exp(-2.0 * z))
}

#[inline(always)]
fn gelu_slice(o: &mut [f32], x: &[f32]) {
    for (o, &v) in o.iter_mut().zip(x) {
        *o = gelu1(v);
    }
}

/// Rows of `x` are `[gate (m), up (m)]`; `o` rows are `gelu(gate) * up`.
#[inline(always)]
fn geglu_rows(o: &mut [f32], x: &[f32], m: usize) {
    for (o, x) in o.chunks_exact_mut(m).zip(x.chunks_exact(2 * m)) {
        let (g, u) = x.split_at(m);
        for ((o, &g), &u) in o.iter_mut().zip(g).zip(u) {
            *o = gelu1(g) * u;
        }
    }
}

const LANES: usize = 16;

/// max and sum over 16 independent lanes so the reductions vectorize.
#[inline(always)]
fn lane_max(x: &[f32]) -> f32 {
    let mut m = [f32::NEG_INFINITY; LANES];
    let mut chunks = x.chunks_exact(LANES);
    for c in &mut chunks {
        for i in 0..LANES {
            m[i] = if c[i] > m[i] { c[i] } else { m[i] };
        }
    }
    let tail = chunks
        .remainder()
        .iter()
        .copied()
        .fold(f32::NEG_INFINITY, f32::max);
    m.iter().copied().fold(tail, f32::max)
}

#[inline(always)]
fn lane_sum(x: &[f32]) -> f32 {
    let mut s = [0f32; LANES];
    let mut chunks = x.chunks_exact(LANES);
    for c in &mut chunks {
        for i in 0..LANES {
            s[i] += c[i];
        }
    }
    let tail: f32 = chunks.remainder().iter().sum();
    s.iter().sum::<f32>() + tail
}

/// Softmax over the concatenation of a row of `a` (`pa` wide) and a row of `b` (`pb` wide):
/// the `a` part goes to `oa` rows and the `b` part to `ob` rows, so each part of the result
/// stays one contiguous matrix (one gemm each afterwards).
#[inline(always)]
fn joint_softmax_rows(oa: &mut [f32], ob: &mut [f32], a: &[f32], b: &[f32], pa: usize, pb: usize) {
    let rows = oa.chunks_exact_mut(pa).zip(ob.chunks_exact_mut(pb));
    for ((oa, ob), (a, b)) in rows.zip(a.chunks_exact(pa).zip(b.chunks_exact(pb))) {
        let max = lane_max(a).max(lane_max(b));
        for (o, &v) in oa.iter_mut().zip(a) {
            *o = exp(v - max);
        }
        for (o, &v) in ob.iter_mut().zip(b) {
            *o = exp(v - max);
        }
        let inv = 1.0 / (lane_sum(oa) + lane_sum(ob));
        // Two loops: a chained iterator does not vectorize.
        for o in oa.iter_mut() {
            *o *= inv;
        }
        for o in ob.iter_mut() {
            *o *= inv;
        }
    }
}

/// Softmax of each `dim`-wide row of `x`, in place (the same arithmetic as
/// [`softmax_rows`]).
#[inline(always)]
fn softmax_rows_in_place(x: &mut [f32], dim: usize) {
    for row in x.chunks_exact_mut(dim) {
        let max = lane_max(row);
        for v in row.iter_mut() {
            *v = exp(*v - max);
        }
        let inv = 1.0 / lane_sum(row);
        for v in row.iter_mut() {
            *v *= inv;
        }
    }
}

#[inline(always)]
fn softmax_rows(o: &mut [f32], x: &[f32], dim: usize) {
    for (o, x) in o.chunks_exact_mut(dim).zip(x.chunks_exact(dim)) {
        let max = lane_max(x);
        for (o, &v) in o.iter_mut().zip(x) {
            *o = exp(v - max);
        }
        let sum = lane_sum(o);
        let inv = 1.0 / sum;
        for o in o.iter_mut() {
            *o *= inv;
        }
    }
}

/// `$name(args)` runs `$body(args)` compiled for AVX-512 (which implies FMA) or AVX2 with
/// FMA when the CPU has them, else for the baseline. Rust never fuses a*b+c on its own, so
/// every variant computes bit-identical results; an explicit `f32::mul_add` is one
/// instruction in the wide variants and a call to libm's `fmaf` in the baseline, exactly
/// rounded in both (`model::image`'s resize needs it for torch's rounding).
macro_rules! multiversion {
    ($name:ident => $body:ident($($arg:ident: $ty:ty),*)) => {
        fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                unsafe fn avx512($($arg: $ty),*) {
                    $body($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($arg: $ty),*) {
                    $body($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU supports the instructions the function was compiled for.
                    return unsafe { avx512($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                {
                    // SAFETY: as above.
                    return unsafe { avx2($($arg),*) };
                }
            }
            $body($($arg),*)
        }
    };
}

pub(crate) use multiversion;

multiversion!(gelu_dispatch => gelu_slice(o: &mut [f32], x: &[f32]));
multiversion!(geglu_dispatch => geglu_rows(o: &mut [f32], x: &[f32], m: usize));
multiversion!(softmax_dispatch => softmax_rows(o: &mut [f32], x: &[f32], dim: usize));
multiversion!(softmax_in_place_dispatch => softmax_rows_in_place(x: &mut [f32], dim: usize));
multiversion!(joint_dispatch => joint_softmax_rows(
    oa: &mut [f32], ob: &mut [f32], a: &[f32], b: &[f32], pa: usize, pb: usize
));

/// The f32 elements of a contiguous CPU tensor (`model::blas` reads its operands so too).
pub(super) fn contiguous<'a>(s: &'a CpuStorage, l: &Layout) -> Option<&'a [f32]> {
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
        out.par_chunks_mut(CHUNK)
            .zip(x.par_chunks(CHUNK))
            .for_each(|(o, x)| gelu_dispatch(o, x));
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }
}

struct GeGlu;

impl CustomOp1 for GeGlu {
    fn name(&self) -> &'static str {
        "vla-geglu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous(s, l)
            .ok_or_else(|| candle_core::Error::Msg("geglu: contiguous f32 only".into()))?;
        let two_m = *l.dims().last().unwrap_or(&0);
        let m = two_m / 2;
        let rows = x.len().checked_div(two_m).unwrap_or(0);
        let mut out = vec![0f32; rows * m];
        let rows_per_task = (CHUNK / two_m.max(1)).max(1);
        if m > 0 {
            out.par_chunks_mut(rows_per_task * m)
                .zip(x.par_chunks(rows_per_task * two_m))
                .for_each(|(o, x)| geglu_dispatch(o, x, m));
        }
        let mut dims = l.dims().to_vec();
        if let Some(last) = dims.last_mut() {
            *last = m;
        }
        Ok((CpuStorage::F32(out), Shape::from(dims)))
    }
}

struct JointSoftmax;

impl CustomOp2 for JointSoftmax {
    fn name(&self) -> &'static str {
        "vla-joint-softmax"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let err = || candle_core::Error::Msg("joint softmax: contiguous f32 only".into());
        let a = contiguous(s1, l1).ok_or_else(err)?;
        let b = contiguous(s2, l2).ok_or_else(err)?;
        let pa = *l1.dims().last().unwrap_or(&0);
        let pb = *l2.dims().last().unwrap_or(&0);
        let rows = a.len().checked_div(pa).unwrap_or(0);
        if pa == 0
            || pb == 0
            || b.len() != rows * pb
            || l1.dims()[..l1.dims().len() - 1] != l2.dims()[..l2.dims().len() - 1]
        {
            return Err(candle_core::Error::Msg(format!(
                "joint softmax: shapes {:?} and {:?} differ outside the last dim",
                l1.dims(),
                l2.dims()
            )));
        }
        let w = pa + pb;
        // Blocked layout: all rows' `a` parts, then all rows' `b` parts.
        let mut out = vec![0f32; rows * w];
        let (oa, ob) = out.split_at_mut(rows * pa);
        let per = (CHUNK / w).max(1);
        oa.par_chunks_mut(per * pa)
            .zip(ob.par_chunks_mut(per * pb))
            .zip(a.par_chunks(per * pa).zip(b.par_chunks(per * pb)))
            .for_each(|((oa, ob), (a, b))| joint_dispatch(oa, ob, a, b, pa, pb));
        Ok((CpuStorage::F32(out), Shape::from(rows * w)))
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
            .for_each(|(o, x)| softmax_dispatch(o, x, dim));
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

/// `gelu_tanh(x[.., :m]) * x[.., m:]` for `x` `[.., 2m]`.
pub fn geglu(x: &Tensor) -> Result<Tensor> {
    let m = x.dim(candle_core::D::Minus1)? / 2;
    if fast_path(x) {
        x.contiguous()?.apply_op1_no_bwd(&GeGlu)
    } else {
        let g = x.narrow(candle_core::D::Minus1, 0, m)?;
        let u = x.narrow(candle_core::D::Minus1, m, m)?;
        g.gelu()? * u
    }
}

/// `softmax(cat([a, b], last))` without building the concatenation (attention over a shared
/// prefix's keys `a` and the tokens' own keys `b`), returned as its two parts, each
/// contiguous and shaped like its input.
pub fn joint_softmax(a: &Tensor, b: &Tensor) -> Result<(Tensor, Tensor)> {
    if fast_path(a) && fast_path(b) {
        let flat = a
            .contiguous()?
            .apply_op2_no_bwd(&b.contiguous()?, &JointSoftmax)?;
        let na = a.elem_count();
        Ok((
            flat.narrow(0, 0, na)?.reshape(a.shape())?,
            flat.narrow(0, na, b.elem_count())?.reshape(b.shape())?,
        ))
    } else {
        let pa = a.dim(candle_core::D::Minus1)?;
        let pb = b.dim(candle_core::D::Minus1)?;
        let p = softmax_last_dim(&Tensor::cat(&[a, b], candle_core::D::Minus1)?)?;
        Ok((
            p.narrow(candle_core::D::Minus1, 0, pa)?.contiguous()?,
            p.narrow(candle_core::D::Minus1, pa, pb)?.contiguous()?,
        ))
    }
}

/// The most query rows per work item of [`prefix_attention`]: their scores against the
/// prefix and their own keys (`rows x (P + T)` f32, ~625 KB at P + T = 611) stay in the
/// core's L2 cache from the first product to the second instead of going through memory as
/// a whole `[B*rows, P]` matrix and its probabilities.
const ATTENTION_ROWS: usize = 256;

thread_local! {
    /// One scores block per thread, reused by every work item and call.
    static SCORES: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// The f32 values of a contiguous CPU tensor.
fn cpu_f32<'a>(s: &'a Storage, l: &Layout) -> Result<&'a [f32]> {
    match s {
        Storage::Cpu(c) => contiguous(c, l),
        _ => None,
    }
    .ok_or_else(|| candle_core::Error::Msg("prefix attention: contiguous CPU f32 only".into()))
}

/// `softmax(q [kp; ks]^T + [0, bias]) [vp; vs]` for each sample: attention of query rows
/// `q` `[B, R, hd]` (already scaled) over a shared prefix `kp`, `vp` `[P, hd]` followed by
/// each sample's own keys `ks`, `vs` `[B, T, hd]`; `bias` `[T, T]` masks the own keys, row
/// `i` of a sample using bias row `i % T` (rows are query heads times tokens, head-major).
/// Returns `[B, R, hd]`.
///
/// Fused per block of at most [`ATTENTION_ROWS`] rows: two gemms into one cached scores
/// block, the bias, an in-place softmax, two gemms out. Same arithmetic as the unfused ops
/// (one softmax over all `P + T` keys) up to summation order. `None` off the CPU f32 fast path
/// (other devices and dtypes, tensors that carry gradients): the caller composes ops.
#[cfg(test)]
pub fn prefix_attention(
    q: &Tensor,
    kp: &Tensor,
    vp: &Tensor,
    ks: &Tensor,
    vs: &Tensor,
    bias: Option<&Tensor>,
) -> Result<Option<Tensor>> {
    let block = PrefixBlock {
        k: kp,
        v: vp,
        samples: q.dim(0)?,
    };
    prefix_attention_groups(q, &[block], ks, vs, bias)
}

/// The prefix that `samples` consecutive samples of [`prefix_attention_groups`] read:
/// keys and values `[P, hd]` (P may differ between blocks).
#[derive(Clone, Copy)]
pub struct PrefixBlock<'a> {
    pub k: &'a Tensor,
    pub v: &'a Tensor,
    pub samples: usize,
}

/// [`prefix_attention`] for samples of several groups, each group reading its own prefix:
/// `prefixes` cover the `B` samples in order. All blocks of all samples are spread over the
/// threads in one parallel loop. A sample's result depends only on its own rows, its own
/// keys and its group's prefix, computed with the same kernels as alone; only the row
/// blocking (by the total number of samples, to keep every thread busy) can change the
/// gemm blocking, so results agree with a group alone to rounding.
pub fn prefix_attention_groups(
    q: &Tensor,
    prefixes: &[PrefixBlock<'_>],
    ks: &Tensor,
    vs: &Tensor,
    bias: Option<&Tensor>,
) -> Result<Option<Tensor>> {
    let fast = [q, ks, vs].into_iter().all(fast_path)
        && prefixes.iter().all(|p| fast_path(p.k) && fast_path(p.v))
        && bias.is_none_or(fast_path);
    if !fast {
        return Ok(None);
    }
    let (b, r, hd) = q.dims3()?;
    let t = ks.dim(1)?;
    let shape_err = || {
        candle_core::Error::Msg(format!(
            "prefix attention: q {:?}, prefixes {:?}, own k {:?} v {:?}, bias {:?}",
            q.dims(),
            prefixes
                .iter()
                .map(|p| (p.k.dims().to_vec(), p.v.dims().to_vec(), p.samples))
                .collect::<Vec<_>>(),
            ks.dims(),
            vs.dims(),
            bias.map(|b| b.dims().to_vec())
        ))
    };
    let prefix_ok = |p: &PrefixBlock<'_>| {
        let n = p.k.dims().first().copied().unwrap_or(0);
        p.k.dims() == [n, hd] && p.v.dims() == [n, hd]
    };
    if !prefixes.iter().all(prefix_ok)
        || prefixes.iter().map(|p| p.samples).sum::<usize>() != b
        || ks.dims() != [b, t, hd]
        || vs.dims() != [b, t, hd]
        || bias.is_some_and(|x| x.dims() != [t, t])
    {
        return Err(shape_err());
    }
    let (q, ks, vs) = (q.contiguous()?, ks.contiguous()?, vs.contiguous()?);
    let kvs: Vec<(Tensor, Tensor)> = prefixes
        .iter()
        .map(|p| Ok((p.k.contiguous()?, p.v.contiguous()?)))
        .collect::<Result<_>>()?;
    let bias = bias.map(|x| x.contiguous()).transpose()?;
    let (qs, ql) = q.storage_and_layout();
    let (kss, ksl) = ks.storage_and_layout();
    let (vss, vsl) = vs.storage_and_layout();
    let qv = cpu_f32(&qs, ql)?;
    let (ksv, vsv) = (cpu_f32(&kss, ksl)?, cpu_f32(&vss, vsl)?);
    let guards: Vec<_> = kvs
        .iter()
        .map(|(k, v)| (k.storage_and_layout(), v.storage_and_layout()))
        .collect();
    let slices: Vec<(&[f32], &[f32])> = guards
        .iter()
        .map(|((ks, kl), (vs, vl))| Ok((cpu_f32(ks, kl)?, cpu_f32(vs, vl)?)))
        .collect::<Result<_>>()?;
    // Each sample's group.
    let group_of: Vec<usize> = prefixes
        .iter()
        .enumerate()
        .flat_map(|(g, p)| std::iter::repeat_n(g, p.samples))
        .collect();
    let bias_guard = bias.as_ref().map(|x| x.storage_and_layout());
    let biasv = match &bias_guard {
        Some((s, l)) => Some(cpu_f32(s, l)?),
        None => None,
    };
    let mut out = vec![0f32; b * r * hd];
    // Equal blocks of at most ATTENTION_ROWS rows, at least two per thread over the batch.
    let threads = rayon::current_num_threads().max(1);
    let blocks = r
        .div_ceil(ATTENTION_ROWS)
        .max((2 * threads).div_ceil(b.max(1)));
    let block_rows = r.div_ceil(blocks).max(1);
    if r * hd > 0 {
        out.par_chunks_mut(r * hd).enumerate().for_each(|(bi, o)| {
            let (kp, vp) = slices[group_of[bi]];
            let own = AttentionKeys {
                kp,
                vp,
                ks: &ksv[bi * t * hd..(bi + 1) * t * hd],
                vs: &vsv[bi * t * hd..(bi + 1) * t * hd],
                bias: biasv,
                hd,
            };
            o.par_chunks_mut(block_rows * hd)
                .enumerate()
                .for_each(|(blk, ob)| {
                    let r0 = blk * block_rows;
                    let rows = ob.len() / hd;
                    let qb = &qv[(bi * r + r0) * hd..(bi * r + r0 + rows) * hd];
                    attention_block(ob, qb, r0, &own);
                });
        });
    }
    Ok(Some(Tensor::from_vec(out, (b, r, hd), q.device())?))
}

/// What one sample's query rows attend to: the shared prefix and its own keys.
struct AttentionKeys<'a> {
    kp: &'a [f32],
    vp: &'a [f32],
    ks: &'a [f32],
    vs: &'a [f32],
    bias: Option<&'a [f32]>,
    hd: usize,
}

/// One block of `q.len() / hd` query rows starting at row `r0` of its sample.
fn attention_block(o: &mut [f32], q: &[f32], r0: usize, k: &AttentionKeys<'_>) {
    let hd = k.hd;
    let (rows, p, t) = (q.len() / hd, k.kp.len() / hd, k.ks.len() / hd);
    let w = p + t;
    // The pointer arithmetic below stays inside these lengths.
    assert!(
        o.len() == rows * hd
            && k.vp.len() == p * hd
            && k.vs.len() == t * hd
            && k.bias.is_none_or(|b| b.len() == t * t)
    );
    SCORES.with_borrow_mut(|s| {
        s.resize(rows * w, 0.0);
        let s = &mut s[..rows * w];
        let rm = |ptr: *const f32, rs: usize| View { ptr, rs, cs: 1 };
        // k^T, read through strides.
        let tr = |ptr: *const f32| View { ptr, rs: 1, cs: hd };
        // SAFETY: every view lies inside its slice (lengths checked above) with the strides
        // of the slice's row-major layout; the destinations do not overlap the inputs.
        unsafe {
            // s[:, :P] = q kp^T and s[:, P:] = q ks^T.
            let sp = s.as_mut_ptr();
            matmul_into(
                sp,
                w,
                false,
                (rows, p, hd),
                rm(q.as_ptr(), hd),
                tr(k.kp.as_ptr()),
            );
            let (sv, qv) = (sp.add(p), rm(q.as_ptr(), hd));
            matmul_into(sv, w, false, (rows, t, hd), qv, tr(k.ks.as_ptr()));
        }
        if let Some(bias) = k.bias.filter(|_| t > 0) {
            for (i, row) in s.chunks_exact_mut(w).enumerate() {
                let tok = (r0 + i) % t;
                for (v, &m) in row[p..].iter_mut().zip(&bias[tok * t..(tok + 1) * t]) {
                    *v += m;
                }
            }
        }
        softmax_in_place_dispatch(s, w);
        // SAFETY: as above; `o` is `[rows, hd]`.
        unsafe {
            // o = probs[:, :P] vp, then o += probs[:, P:] vs.
            let (op, sp) = (o.as_mut_ptr(), s.as_ptr());
            matmul_into(
                op,
                hd,
                false,
                (rows, hd, p),
                rm(sp, w),
                rm(k.vp.as_ptr(), hd),
            );
            let (ps, vs) = (rm(sp.add(p), w), rm(k.vs.as_ptr(), hd));
            matmul_into(op, hd, true, (rows, hd, t), ps, vs);
        }
    });
}

/// A read-only f32 matrix: element `(i, j)` at `ptr + i*rs + j*cs`.
#[derive(Clone, Copy)]
struct View {
    ptr: *const f32,
    rs: usize,
    cs: usize,
}

/// `dst = lhs rhs`, or `dst += lhs rhs` with `accumulate`, for `(m, n, k)`; `dst` is
/// row-major with row stride `dst_rs`. One thread (the callers split the work).
///
/// # Safety
/// Every element the shapes and strides address must lie inside a live allocation, and
/// `dst` must not overlap `lhs` or `rhs`.
unsafe fn matmul_into(
    dst: *mut f32,
    dst_rs: usize,
    accumulate: bool,
    (m, n, k): (usize, usize, usize),
    lhs: View,
    rhs: View,
) {
    let i = |x: usize| x as isize;
    // SAFETY: forwarded to the caller's contract.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            i(dst_rs),
            accumulate,
            lhs.ptr,
            i(lhs.cs),
            i(lhs.rs),
            rhs.ptr,
            i(rhs.cs),
            i(rhs.rs),
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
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

    fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    // The integer exponent read from the mantissa bits equals `n as i32` everywhere in the
    // clamped range, so `exp` is bit-identical to its float->int form.
    #[test]
    fn the_exponent_from_the_mantissa_bits_equals_the_cast() {
        const MAGIC: f32 = 12_582_912.0;
        let mut x = -87.336_54f32;
        while x <= 88.376_26 {
            let t = x * std::f32::consts::LOG2_E + MAGIC;
            let n = t - MAGIC;
            assert_eq!(
                t.to_bits().wrapping_sub(MAGIC.to_bits()) as i32,
                n as i32,
                "x = {x}"
            );
            x += 0.000_731;
        }
    }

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

    /// The fused prefix attention equals one softmax over the concatenated keys, composed
    /// from candle's ops, for shapes that do not fill the row blocks evenly.
    #[test]
    fn prefix_attention_equals_attention_over_the_concatenated_keys() {
        let dev = candle_core::Device::Cpu;
        let (b, g, t, p, hd) = (3, 5, 7, 131, 16);
        let r = g * t; // 35 rows per sample; with 150 below, blocks of 64 end part-full.
        for (rows, masked) in [(r, true), (r, false), (150, false)] {
            let q = Tensor::randn(0f32, 0.5, (b, rows, hd), &dev).unwrap();
            let kp = Tensor::randn(0f32, 1.0, (p, hd), &dev).unwrap();
            let vp = Tensor::randn(0f32, 1.0, (p, hd), &dev).unwrap();
            let ks = Tensor::randn(0f32, 1.0, (b, t, hd), &dev).unwrap();
            let vs = Tensor::randn(0f32, 1.0, (b, t, hd), &dev).unwrap();
            // A causal-style mask: token i sees own keys 0..=i.
            let mask: Vec<f32> = (0..t * t)
                .map(|k| if k % t <= k / t { 0.0 } else { -2.3819763e38 })
                .collect();
            let bias = Tensor::from_vec(mask, (t, t), &dev).unwrap();
            let bias = masked.then_some(&bias);
            if bias.is_some() && rows % t != 0 {
                continue;
            }
            let got = prefix_attention(&q, &kp, &vp, &ks, &vs, bias)
                .unwrap()
                .expect("CPU f32 takes the fused path");

            let keys = Tensor::cat(
                &[&kp.unsqueeze(0).unwrap().repeat((b, 1, 1)).unwrap(), &ks],
                1,
            )
            .unwrap();
            let vals = Tensor::cat(
                &[&vp.unsqueeze(0).unwrap().repeat((b, 1, 1)).unwrap(), &vs],
                1,
            )
            .unwrap();
            let mut scores = q.matmul(&keys.t().unwrap()).unwrap();
            if let Some(bias) = bias {
                let full = Tensor::cat(
                    &[
                        &Tensor::zeros((t, p), candle_core::DType::F32, &dev).unwrap(),
                        bias,
                    ],
                    1,
                )
                .unwrap()
                .repeat((g, 1))
                .unwrap();
                scores = scores.broadcast_add(&full).unwrap();
            }
            let want = candle_nn::ops::softmax_last_dim(&scores)
                .unwrap()
                .matmul(&vals)
                .unwrap();
            assert_eq!(got.dims(), want.dims());
            let e = max_abs_diff(&got, &want);
            assert!(e < 1e-5, "rows {rows}, masked {masked}: off by {e}");
        }
        // Off the fast path (here: a dtype it does not take) the caller composes ops.
        let q16 = Tensor::zeros((1, 4, hd), candle_core::DType::BF16, &dev).unwrap();
        let k = Tensor::zeros((p, hd), candle_core::DType::BF16, &dev).unwrap();
        let own = Tensor::zeros((1, 4, hd), candle_core::DType::BF16, &dev).unwrap();
        assert!(prefix_attention(&q16, &k, &k, &own, &own, None)
            .unwrap()
            .is_none());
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
        let gg = geglu(&x.narrow(1, 0, 128).unwrap()).unwrap();
        let want =
            (x.narrow(1, 0, 64).unwrap().gelu().unwrap() * x.narrow(1, 64, 64).unwrap()).unwrap();
        let e = max_abs_diff(&gg, &want);
        assert!(e < 1e-5, "geglu off by {e}");
        let (a, b) = (x.narrow(1, 0, 100).unwrap(), x.narrow(1, 100, 29).unwrap());
        let (ja, jb) = joint_softmax(&a, &b).unwrap();
        let j = Tensor::cat(&[&ja, &jb], 1).unwrap();
        let e = max_abs_diff(&j, &candle_nn::ops::softmax_last_dim(&x).unwrap());
        assert!(e < 1e-6, "joint softmax off by {e}");
        let d = (softmax_last_dim(&x).unwrap() - candle_nn::ops::softmax_last_dim(&x).unwrap())
            .unwrap()
            .abs()
            .unwrap();
        assert!(d.max_all().unwrap().to_scalar::<f32>().unwrap() < 1e-6);
    }
}
