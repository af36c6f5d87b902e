//! Where the model runs and in which dtype: resolved once when a checkpoint is loaded.
//!
//! `f32` computes everything in f32 (the only mode on CPU in serving, `docs/MODEL.md#precision`). `bf16`
//! follows LeRobot's mixed rule: the VLM and action-expert matrices (attention and MLP
//! projections, the token embedding) are held and multiplied in bf16, while SigLIP, the
//! multi-modal projector, every norm (the adaptive norms' dense layers too) and the small
//! projections (state, action in/out, time MLPs) stay f32; norms and softmax compute in f32.
//! The noise is always generated on the host, so every placement draws the same samples.

use candle_core::{DType, Device};

use super::keys;
use super::{ModelError, Result};

/// The compute dtype of the VLM and expert stacks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Precision {
    #[default]
    F32,
    Bf16,
}

impl Precision {
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "f32" | "float32" => Ok(Precision::F32),
            "bf16" | "bfloat16" => Ok(Precision::Bf16),
            other => Err(ModelError::invalid(
                "--dtype",
                format!("`{other}` is not one of f32, bf16"),
            )),
        }
    }

    pub fn as_str(&self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
        }
    }

    /// The candle dtype of the stacks' matrices and hidden states.
    pub fn dtype(&self) -> DType {
        match self {
            Precision::F32 => DType::F32,
            Precision::Bf16 => DType::BF16,
        }
    }
}

/// A device and a precision.
#[derive(Debug, Clone)]
pub struct Placement {
    pub device: Device,
    pub precision: Precision,
}

impl Default for Placement {
    fn default() -> Self {
        Placement {
            device: Device::Cpu,
            precision: Precision::F32,
        }
    }
}

impl Placement {
    /// Parses `cpu`, `cuda` or `cuda:N`; a CUDA device in a build without `--features
    /// cuda`, or one the driver cannot open, is an error naming the flag.
    pub fn device(s: &str) -> Result<Device> {
        let ordinal = match s {
            "cpu" => return Ok(Device::Cpu),
            "cuda" => 0,
            _ => s
                .strip_prefix("cuda:")
                .and_then(|n| n.parse::<usize>().ok())
                .ok_or_else(|| {
                    ModelError::invalid("--device", format!("`{s}` is not cpu, cuda or cuda:N"))
                })?,
        };
        if !candle_core::utils::cuda_is_available() {
            return Err(ModelError::invalid(
                "--device",
                format!("`{s}`: this binary was built without CUDA support (build it with --features cuda)"),
            ));
        }
        Device::new_cuda(ordinal)
            .map_err(|e| ModelError::invalid("--device", format!("cannot open `{s}`: {e}")))
    }

    /// Whether a checkpoint tensor is held in the compute dtype (else f32): PI's VLM and
    /// expert linear weights and the token embedding; SmolVLA's whole VLM (vision tower and
    /// connector too) and expert, as LeRobot loads them in bf16; never a norm.
    pub fn keeps_compute_dtype(key: &str) -> bool {
        (key.starts_with(keys::VLM)
            || key.starts_with(keys::EXPERT)
            || key.starts_with(keys::SMOLVLA))
            && !key.contains("norm")
    }

    /// The dtype a checkpoint tensor is held in.
    pub fn dtype_of(&self, key: &str) -> DType {
        if Self::keeps_compute_dtype(key) {
            self.precision.dtype()
        } else {
            DType::F32
        }
    }

    /// `cpu` / `cuda:N` and the precision, as logged and reported.
    pub fn describe(&self) -> String {
        let dev = match &self.device {
            Device::Cpu => "cpu".to_string(),
            Device::Cuda(_) => match self.device.location() {
                candle_core::DeviceLocation::Cuda { gpu_id } => format!("cuda:{gpu_id}"),
                _ => "cuda".into(),
            },
            Device::Metal(_) => "metal".into(),
        };
        format!("{dev} {}", self.precision.as_str())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_mixed_rule_keeps_vision_norms_and_small_projections_f32() {
        let p = Placement {
            device: Device::Cpu,
            precision: Precision::Bf16,
        };
        let vlm = format!("{}.layers.0.self_attn.q_proj.weight", keys::VLM);
        let exp = format!("{}.layers.3.mlp.down_proj.weight", keys::EXPERT);
        let emb = format!("{}.embed_tokens.weight", keys::VLM);
        assert_eq!(p.dtype_of(&vlm), DType::BF16);
        assert_eq!(p.dtype_of(&exp), DType::BF16);
        assert_eq!(p.dtype_of(&emb), DType::BF16);
        for key in [
            format!("{}.layers.0.input_layernorm.weight", keys::VLM),
            format!(
                "{}.layers.0.post_attention_layernorm.dense.weight",
                keys::EXPERT
            ),
            format!("{}.norm.weight", keys::EXPERT),
            format!("{}.encoder.layers.0.mlp.fc1.weight", keys::VISION),
            format!("{}.weight", keys::PROJECTOR),
            "action_in_proj.weight".into(),
            "state_proj.weight".into(),
            "time_mlp_in.weight".into(),
        ] {
            assert_eq!(p.dtype_of(&key), DType::F32, "{key}");
        }
        assert_eq!(Placement::default().dtype_of(&vlm), DType::F32);
    }

    #[test]
    fn devices_and_dtypes_parse_with_errors_naming_the_flag() {
        assert!(Placement::device("cpu").unwrap().is_cpu());
        let e = Placement::device("gpu0").unwrap_err().to_string();
        assert!(e.contains("--device") && e.contains("cuda:N"), "{e}");
        if !candle_core::utils::cuda_is_available() {
            let e = Placement::device("cuda:0").unwrap_err().to_string();
            assert!(e.contains("--features cuda"), "{e}");
        }
        assert_eq!(Precision::parse("bf16").unwrap(), Precision::Bf16);
        let e = Precision::parse("fp8").unwrap_err().to_string();
        assert!(e.contains("--dtype") && e.contains("f32, bf16"), "{e}");
    }
}
