//! Real-time chunking (RTC) guidance, as LeRobot 0.6.1 computes it
//! (`lerobot/policies/rtc/modeling_rtc.py`, `RTCProcessor.denoise_step`, applied by
//! `policies/common/flow_matching.py::euler_integrate` around every Euler step of PI0 and
//! PI0.5).
//!
//! A new chunk is guided towards the part of the previous chunk the robot has not executed
//! yet (the "left-over", in the policy's normalized action space). At each Euler step, at
//! time `t` (1 -> 0) with `tau = 1 - t` and the unguided velocity `v_t` at `x_t`:
//!
//! ```text
//! x1  = x_t - t * v_t                      (the predicted clean chunk)
//! err = (prev - x1) * W                    (W per time step of the chunk, broadcast over dims)
//! c   = (1 - tau) / tau                    (+inf at t = 1 becomes max_w)
//! inv_r2 = ((1 - tau)^2 + tau^2) / (1 - tau)^2
//! v   = v_t - min(c * inv_r2, max_w) * err (a +inf product also becomes max_w)
//! ```
//!
//! LeRobot writes the correction as an autograd gradient of `x1` with respect to `x_t`, but
//! `x_t` gets `requires_grad` only after `v_t` is computed, so the gradient is `err` itself
//! (no Jacobian of the network): that is what is computed here.
//!
//! Details reproduced from LeRobot (checked bit for bit against torch in the unit tests):
//! - `prev` is zero-padded to `[horizon, max_action_dim]` (the padded action dims are pulled
//!   towards 0 too); the execution horizon is clamped to the left-over's length;
//! - the weights `W` come from `get_prefix_weights(min(d, h), h, horizon)` in f32 (torch's
//!   f32 `linspace`, its `expm1` for EXP);
//! - `tau` is the Python float `1 - t` rounded to f32 (`torch.as_tensor`), and every product
//!   above is in f32; `x1` uses `t` rounded to f32 (a Python float times an f32 tensor).

use candle_core::{Device, Tensor};

use super::{ModelError, Result};

/// How the guidance weight falls over the chunk's time steps (LeRobot's
/// `RTCAttentionSchedule`): all from `start = min(d, h)` (full weight before it) to `end = h`
/// (zero from it on).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RtcSchedule {
    /// 1 before `start`, 0 from it on.
    Zeros,
    /// 1 before `end`, 0 from it on.
    Ones,
    /// 1 before `start`, a linear ramp from 1 to 0 (both ends excluded) over
    /// `start..end`, 0 from `end` on.
    Linear,
    /// As `Linear` with the ramp `w` replaced by `w * expm1(w) / (e - 1)`.
    Exp,
}

impl RtcSchedule {
    /// LeRobot's names (`ZEROS`, `ONES`, `LINEAR`, `EXP`), case-insensitive.
    pub fn parse(s: &str) -> Option<Self> {
        match s.to_ascii_uppercase().as_str() {
            "ZEROS" => Some(RtcSchedule::Zeros),
            "ONES" => Some(RtcSchedule::Ones),
            "LINEAR" => Some(RtcSchedule::Linear),
            "EXP" => Some(RtcSchedule::Exp),
            _ => None,
        }
    }

    pub fn as_str(&self) -> &'static str {
        match self {
            RtcSchedule::Zeros => "ZEROS",
            RtcSchedule::Ones => "ONES",
            RtcSchedule::Linear => "LINEAR",
            RtcSchedule::Exp => "EXP",
        }
    }
}

/// The RTC settings of one request.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RtcConfig {
    pub schedule: RtcSchedule,
    /// `d`: the time steps that will have run before the new chunk arrives.
    pub inference_delay: usize,
    /// `h`: how far into the chunk the left-over guides (clamped to the left-over's length).
    pub execution_horizon: usize,
    /// The cap of the guidance weight (LeRobot's default 10).
    pub max_guidance_weight: f32,
}

/// torch's f32 `linspace(start, end, steps)` on the CPU: `step = (end - start) / (steps - 1)`
/// in f32; the first half counted up from `start` (`start + step * i`), the second half down
/// from `end` (`end - step * (steps - 1 - i)`), each product and sum fused into one FMA as
/// torch's x86-64 AVX2 kernel is compiled (checked bit for bit against torch 2.11 for every
/// length up to 59; a torch build without FMA would round the last bit differently).
fn linspace_f32(start: f32, end: f32, steps: usize) -> Vec<f32> {
    match steps {
        0 => Vec::new(),
        1 => vec![start],
        _ => {
            let step = (end - start) / (steps - 1) as f32;
            let halfway = steps / 2;
            (0..steps)
                .map(|i| {
                    if i < halfway {
                        step.mul_add(i as f32, start)
                    } else {
                        (-step).mul_add((steps - i - 1) as f32, end)
                    }
                })
                .collect()
        }
    }
}

/// LeRobot's `get_prefix_weights(start, end, total)`: `[total]` weights per time step.
pub fn prefix_weights(schedule: RtcSchedule, start: usize, end: usize, total: usize) -> Vec<f32> {
    let start = start.min(end);
    // `_linweights`: the inner points of linspace(1, 0, n + 2) over start..min(end, total).
    let ramp = || -> Vec<f32> {
        let skip = total.saturating_sub(end);
        let n = total as i64 - skip as i64 - start as i64;
        if end <= start || n <= 0 {
            return Vec::new();
        }
        let n = n as usize;
        let l = linspace_f32(1.0, 0.0, n + 2);
        l[1..n + 1].to_vec()
    };
    // `_add_trailing_zeros`, then `_add_leading_ones`.
    let assemble = |ramp: Vec<f32>| -> Vec<f32> {
        let mut w = vec![1.0f32; start.min(total)];
        w.extend(ramp);
        w.extend(std::iter::repeat_n(0.0, total.saturating_sub(end)));
        w
    };
    match schedule {
        RtcSchedule::Zeros => (0..total)
            .map(|i| if i < start { 1.0 } else { 0.0 })
            .collect(),
        RtcSchedule::Ones => (0..total)
            .map(|i| if i < end { 1.0 } else { 0.0 })
            .collect(),
        RtcSchedule::Linear => assemble(ramp()),
        RtcSchedule::Exp => {
            // `lin * torch.expm1(lin).div(math.e - 1)`: the divisor is the Python float
            // e - 1 rounded to f32. torch's f32 expm1 (Sleef, 1 ulp) is correctly rounded for
            // all but a few of these inputs; the f64 expm1 rounded to f32 reproduces it bit for
            // bit there and within one ulp elsewhere (glibc's `expm1f` is off more often).
            let e1 = (std::f64::consts::E - 1.0) as f32;
            let expm1 = |w: f32| (w as f64).exp_m1() as f32;
            assemble(ramp().into_iter().map(|w| w * (expm1(w) / e1)).collect())
        }
    }
}

/// `torch.nan_to_num(x, posinf=pos)`: NaN -> 0, +inf -> `pos`, -inf -> the lowest f32.
fn nan_to_num(x: f32, pos: f32) -> f32 {
    if x.is_nan() {
        0.0
    } else if x == f32::INFINITY {
        pos
    } else if x == f32::NEG_INFINITY {
        f32::MIN
    } else {
        x
    }
}

/// The guidance weight at flow time `time` (the sampler's f64 `1 + k * dt`), as LeRobot:
/// `min(nan_to_num(c * inv_r2), max_w)` in f32 with `c = nan_to_num((1 - tau) / tau)`.
pub fn guidance_weight(time: f64, max_w: f32) -> f32 {
    let tau = (1.0 - time) as f32;
    let one_minus = 1.0f32 - tau;
    let sq = one_minus * one_minus;
    let inv_r2 = (sq + tau * tau) / sq;
    let c = nan_to_num(one_minus / tau, max_w);
    let w = nan_to_num(c * inv_r2, max_w);
    // torch.minimum propagates NaN; neither operand is NaN here.
    if w < max_w {
        w
    } else {
        max_w
    }
}

/// The RTC guidance of one request: its left-over and weights, ready on the policy's device.
pub struct Guidance {
    /// The left-over, normalized, zero-padded to `[1, horizon, max_action_dim]`.
    prev: Tensor,
    /// The per-time-step weights `[1, horizon, 1]`.
    weights: Tensor,
    weights_host: Vec<f32>,
    execution_horizon: usize,
    config: RtcConfig,
}

impl Guidance {
    /// Builds the guidance from the left-over `prev` `[len, dim]` (row-major, normalized;
    /// `dim` is the real action dim or the padded one, at most `max_action_dim`).
    ///
    /// Assumes what the engine validates: `1 <= len <= horizon`,
    /// `config.inference_delay <= len`, finite values and `max_guidance_weight > 0`. The
    /// execution horizon is clamped to `len` (as LeRobot does); only a `prev` whose size is
    /// not `len * dim` is an error here.
    pub fn new(
        prev: &[f32],
        len: usize,
        dim: usize,
        horizon: usize,
        max_action_dim: usize,
        config: &RtcConfig,
        device: &Device,
    ) -> Result<Self> {
        if prev.len() != len * dim || dim > max_action_dim || len > horizon {
            return Err(ModelError::invalid(
                "prev_chunk_left_over",
                format!(
                    "expected {len} x {dim} values (at most {horizon} x {max_action_dim}), got {}",
                    prev.len()
                ),
            ));
        }
        let mut padded = vec![0f32; horizon * max_action_dim];
        if dim > 0 {
            for (dst, src) in padded
                .chunks_exact_mut(max_action_dim)
                .zip(prev.chunks_exact(dim))
            {
                dst[..dim].copy_from_slice(src);
            }
        }
        let h = config.execution_horizon.min(len);
        let weights_host = prefix_weights(config.schedule, config.inference_delay, h, horizon);
        Ok(Guidance {
            prev: Tensor::from_vec(padded, (1, horizon, max_action_dim), device)?,
            weights: Tensor::from_vec(weights_host.clone(), (1, horizon, 1), device)?,
            weights_host,
            execution_horizon: h,
            config: *config,
        })
    }

    /// The settings it was built with (the execution horizon as given, not clamped).
    pub fn config(&self) -> &RtcConfig {
        &self.config
    }

    /// The execution horizon after clamping to the left-over's length.
    pub fn execution_horizon(&self) -> usize {
        self.execution_horizon
    }

    /// The weight per time step of the chunk, `[horizon]`.
    pub fn weights(&self) -> &[f32] {
        &self.weights_host
    }

    /// The guided velocity for rows `x` `[n, horizon, max_action_dim]` with unguided
    /// velocity `v` (same shape) at flow time `time` (f64 `1 + k * dt`).
    pub fn guide(&self, x: &Tensor, v: &Tensor, time: f64) -> Result<Tensor> {
        // x1 = x_t - t * v_t, with t rounded to f32 (candle's affine multiplies in f32).
        let t32 = time as f32;
        let x1 = (x - (v * t32 as f64)?)?;
        let err = self.prev.broadcast_sub(&x1)?.broadcast_mul(&self.weights)?;
        let w = guidance_weight(time, self.config.max_guidance_weight);
        Ok((v - (err * w as f64)?)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linspace_matches_torch_f32() {
        // torch.linspace(1, 0, 7, dtype=float32), bit patterns.
        let want: [u32; 7] = [
            0x3f80_0000,
            0x3f55_5555,
            0x3f2a_aaaa,
            0x3f00_0000,
            0x3eaa_aaab,
            0x3e2a_aaab,
            0x0000_0000,
        ];
        let got: Vec<u32> = linspace_f32(1.0, 0.0, 7)
            .iter()
            .map(|x| x.to_bits())
            .collect();
        assert_eq!(got, want);
    }

    // Where the FMA matters: torch.linspace(1, 0, 48)[15:25] on x86-64 (AVX2), bits.
    #[test]
    fn linspace_fuses_like_torch() {
        let want: [u32; 10] = [
            0x3f2e_4c42,
            0x3f28_d9e0,
            0x3f23_677d,
            0x3f1d_f51b,
            0x3f18_82b9,
            0x3f13_1057,
            0x3f0d_9df5,
            0x3f08_2b93,
            0x3f02_b931,
            0x3efa_8d9d,
        ];
        let got: Vec<u32> = linspace_f32(1.0, 0.0, 48)[15..25]
            .iter()
            .map(|x| x.to_bits())
            .collect();
        assert_eq!(got, want);
    }

    // LeRobot's guidance weight (torch f32 ops on `torch.as_tensor(1 - time)`), bits, for
    // 10 steps with max 10 and 7 steps with max 5.
    #[test]
    fn guidance_weights_equal_lerobots() {
        let ten: [u32; 10] = [
            0x4120_0000,
            0x4111_c71c,
            0x4088_0000,
            0x4030_c30c,
            0x400a_aaab,
            0x4000_0000,
            0x400a_aaab,
            0x4030_c30d,
            0x4088_0001,
            0x4111_c71a,
        ];
        let seven: [u32; 7] = [
            0x40a0_0000,
            0x40a0_0000,
            0x4039_999a,
            0x4005_5555,
            0x4005_5556,
            0x4039_999a,
            0x40a0_0000,
        ];
        for (steps, max_w, want) in [(10usize, 10.0f32, &ten[..]), (7, 5.0, &seven[..])] {
            let got: Vec<u32> = (0..steps)
                .map(|k| guidance_weight(1.0 + k as f64 * (-1.0 / steps as f64), max_w).to_bits())
                .collect();
            assert_eq!(got, want, "{steps} steps");
        }
    }

    #[test]
    fn guidance_weight_is_capped_at_t_1() {
        assert_eq!(guidance_weight(1.0, 10.0), 10.0);
        assert_eq!(guidance_weight(1.0, 0.5), 0.5);
        // tau = 0.9: c = 1/9, inv_r2 = 82: about 9.11.
        let w = guidance_weight(0.1, 10.0);
        assert!((w - 9.111_111).abs() < 1e-5, "{w}");
    }

    #[test]
    fn schedules_have_the_documented_shape() {
        let lin = prefix_weights(RtcSchedule::Linear, 3, 10, 50);
        assert_eq!(lin.len(), 50);
        assert!(lin[..3].iter().all(|&w| w == 1.0));
        assert!(lin[3..10].windows(2).all(|p| p[0] > p[1]) && lin[3] < 1.0 && lin[9] > 0.0);
        assert!(lin[10..].iter().all(|&w| w == 0.0));
        let z = prefix_weights(RtcSchedule::Zeros, 4, 10, 50);
        assert_eq!(z.iter().filter(|&&w| w == 1.0).count(), 4);
        let o = prefix_weights(RtcSchedule::Ones, 4, 10, 50);
        assert_eq!(o.iter().filter(|&&w| w == 1.0).count(), 10);
        // d > h: start = min(d, h).
        assert_eq!(
            prefix_weights(RtcSchedule::Linear, 12, 10, 50),
            prefix_weights(RtcSchedule::Ones, 0, 10, 50)
        );
    }
}
