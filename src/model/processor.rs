//! LeRobot's processors, as the checkpoint's `policy_preprocessor.json` /
//! `policy_postprocessor.json` describe them: state/action (un)normalization with the
//! stats from the safetensors files they name, and prompt building + tokenization
//! (PI0 and SmolVLA: `task + "\n"`; PI0.5: `Task: <task>, State: <256 bins>;\nAction: `).

use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::{ModelError, PolicyKind, Result};

/// A LeRobot normalization mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NormMode {
    Identity,
    MeanStd,
    MinMax,
    Quantiles,
    Quantile10,
}

impl NormMode {
    fn parse(s: &str, path: &Path) -> Result<Self> {
        Ok(match s {
            "IDENTITY" => NormMode::Identity,
            "MEAN_STD" => NormMode::MeanStd,
            "MIN_MAX" => NormMode::MinMax,
            "QUANTILES" => NormMode::Quantiles,
            "QUANTILE10" => NormMode::Quantile10,
            other => {
                return Err(ModelError::Checkpoint {
                    path: path.to_path_buf(),
                    msg: format!("unknown normalization mode `{other}`"),
                })
            }
        })
    }

    /// The two stats this mode reads (`lo`/`hi` or `mean`/`std`).
    fn stat_names(self) -> Option<(&'static str, &'static str)> {
        match self {
            NormMode::Identity => None,
            NormMode::MeanStd => Some(("mean", "std")),
            NormMode::MinMax => Some(("min", "max")),
            NormMode::Quantiles => Some(("q01", "q99")),
            NormMode::Quantile10 => Some(("q10", "q90")),
        }
    }
}

/// Normalization of one feature, elementwise over its real dims, in f32 with LeRobot's
/// exact operation order.
#[derive(Debug, Clone)]
pub struct Normalizer {
    mode: NormMode,
    a: Vec<f32>,
    b: Vec<f32>,
    eps: f32,
}

impl Normalizer {
    pub fn identity(dim: usize) -> Self {
        Normalizer {
            mode: NormMode::Identity,
            a: vec![0.0; dim],
            b: vec![1.0; dim],
            eps: 1e-8,
        }
    }

    pub fn mode(&self) -> NormMode {
        self.mode
    }

    fn denom(&self, i: usize) -> f32 {
        let d = self.b[i] - self.a[i];
        if d == 0.0 {
            self.eps
        } else {
            d
        }
    }

    /// Normalizes `x` (its length a multiple of the feature dim).
    pub fn normalize(&self, x: &[f32]) -> Vec<f32> {
        let dim = self.a.len();
        x.iter()
            .enumerate()
            .map(|(j, &v)| {
                let i = j % dim;
                match self.mode {
                    NormMode::Identity => v,
                    NormMode::MeanStd => (v - self.a[i]) / (self.b[i] + self.eps),
                    NormMode::MinMax | NormMode::Quantiles | NormMode::Quantile10 => {
                        2.0 * (v - self.a[i]) / self.denom(i) - 1.0
                    }
                }
            })
            .collect()
    }

    /// Inverse of [`Normalizer::normalize`].
    pub fn unnormalize(&self, x: &[f32]) -> Vec<f32> {
        let dim = self.a.len();
        x.iter()
            .enumerate()
            .map(|(j, &v)| {
                let i = j % dim;
                match self.mode {
                    NormMode::Identity => v,
                    NormMode::MeanStd => v * self.b[i] + self.a[i],
                    NormMode::MinMax => (v + 1.0) / 2.0 * self.denom(i) + self.a[i],
                    NormMode::Quantiles | NormMode::Quantile10 => {
                        (v + 1.0) * self.denom(i) / 2.0 + self.a[i]
                    }
                }
            })
            .collect()
    }
}

#[derive(Deserialize)]
struct PipelineJson {
    steps: Vec<StepJson>,
}

#[derive(Deserialize)]
struct StepJson {
    registry_name: Option<String>,
    #[serde(default)]
    config: serde_json::Value,
    state_file: Option<String>,
}

/// Loads the normalizer for `feature` (`observation.state` or `action`) from the
/// (un)normalizer step `step_name` of a processor pipeline file.
fn load_normalizer(
    dir: &Path,
    file: &str,
    step_name: &str,
    feature: &str,
    dim: usize,
) -> Result<Normalizer> {
    let path = dir.join(file);
    let pipeline: PipelineJson = super::config::read_json(&path)?;
    let step = pipeline
        .steps
        .iter()
        .find(|s| s.registry_name.as_deref() == Some(step_name))
        .ok_or_else(|| ModelError::Checkpoint {
            path: path.clone(),
            msg: format!("no `{step_name}` step"),
        })?;
    let cfg = &step.config;
    let eps = cfg.get("eps").and_then(|v| v.as_f64()).unwrap_or(1e-8) as f32;
    let ftype = cfg
        .get("features")
        .and_then(|f| f.get(feature))
        .and_then(|f| f.get("type"))
        .and_then(|t| t.as_str())
        .unwrap_or(if feature == "action" {
            "ACTION"
        } else {
            "STATE"
        });
    let mode = match cfg
        .get("norm_map")
        .and_then(|m| m.get(ftype))
        .and_then(|v| v.as_str())
    {
        Some(s) => NormMode::parse(s, &path)?,
        None => NormMode::Identity,
    };
    let Some((lo, hi)) = mode.stat_names() else {
        return Ok(Normalizer {
            eps,
            ..Normalizer::identity(dim)
        });
    };
    let state_file = step
        .state_file
        .as_deref()
        .ok_or_else(|| ModelError::Checkpoint {
            path: path.clone(),
            msg: format!("`{step_name}` names no state_file with the {feature} stats"),
        })?;
    let stats_path: PathBuf = dir.join(state_file);
    let bytes = std::fs::read(&stats_path).map_err(|source| ModelError::Io {
        path: stats_path.clone(),
        source,
    })?;
    let tensors = candle_core::safetensors::load_buffer(&bytes, &candle_core::Device::Cpu)
        .map_err(|e| ModelError::Checkpoint {
            path: stats_path.clone(),
            msg: format!("not a readable safetensors file: {e}"),
        })?;
    let get = |stat: &str| -> Result<Vec<f32>> {
        let key = format!("{feature}.{stat}");
        let t = tensors.get(&key).ok_or_else(|| ModelError::MissingTensor {
            key: key.clone(),
            expected: vec![dim],
        })?;
        if t.dims() != [dim] {
            return Err(ModelError::TensorShape {
                key,
                expected: vec![dim],
                got: t.dims().to_vec(),
            });
        }
        Ok(t.to_dtype(candle_core::DType::F32)?.to_vec1::<f32>()?)
    };
    Ok(Normalizer {
        mode,
        a: get(lo)?,
        b: get(hi)?,
        eps,
    })
}

/// The state and action normalizers of a checkpoint.
#[derive(Debug, Clone)]
pub struct Normalizers {
    pub state: Normalizer,
    pub action: Normalizer,
}

impl Normalizers {
    pub fn load(dir: &Path, state_dim: usize, action_dim: usize) -> Result<Self> {
        Ok(Normalizers {
            state: load_normalizer(
                dir,
                "policy_preprocessor.json",
                "normalizer_processor",
                "observation.state",
                state_dim,
            )?,
            action: load_normalizer(
                dir,
                "policy_postprocessor.json",
                "unnormalizer_processor",
                "action",
                action_dim,
            )?,
        })
    }
}

/// The prompt LeRobot tokenizes for a task.
pub fn build_prompt(kind: PolicyKind, task: &str, state_norm: &[f32]) -> String {
    match kind {
        // SmolVLA's `smolvla_new_line_processor` is PI0's rule.
        PolicyKind::Pi0 | PolicyKind::SmolVla => {
            if task.ends_with('\n') {
                task.to_string()
            } else {
                format!("{task}\n")
            }
        }
        PolicyKind::Pi05 => {
            // Python's str.strip() also strips the separators \x1c..=\x1f.
            let cleaned = task
                .trim_matches(|c: char| c.is_whitespace() || ('\x1c'..='\x1f').contains(&c))
                .replace(['_', '\n'], " ");
            let bins: Vec<String> = state_norm
                .iter()
                .map(|&x| state_bin(x).to_string())
                .collect();
            format!("Task: {cleaned}, State: {};\nAction: ", bins.join(" "))
        }
    }
}

/// `np.digitize(x, np.linspace(-1, 1, 257)[:-1]) - 1`: the number of bin edges
/// `-1 + i/128` (i in 0..256) that are <= x, minus one. Values below -1 give -1 and values
/// at or above 1 - 1/128 give 255, as in LeRobot.
pub fn state_bin(x: f32) -> i32 {
    let x = x as f64;
    let count = (0..256).filter(|&i| -1.0 + i as f64 / 128.0 <= x).count() as i32;
    count - 1
}

/// A HuggingFace `tokenizer.json` with LeRobot's truncation.
#[derive(Clone)]
pub struct PromptTokenizer {
    inner: tokenizers::Tokenizer,
    max_len: usize,
}

impl std::fmt::Debug for PromptTokenizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PromptTokenizer")
            .field("max_len", &self.max_len)
            .finish_non_exhaustive()
    }
}

impl PromptTokenizer {
    pub fn load(path: &Path, max_len: usize) -> Result<Self> {
        let mut inner = tokenizers::Tokenizer::from_file(path)
            .map_err(|e| ModelError::Tokenizer(format!("cannot load {}: {e}", path.display())))?;
        // Padding or truncation stored in the file would add pad ids as real tokens (we
        // drop padding instead of masking it) or override `tokenizer_max_length`.
        inner.with_padding(None);
        inner.with_truncation(None).map_err(|e| {
            ModelError::Tokenizer(format!("cannot configure {}: {e}", path.display()))
        })?;
        Ok(PromptTokenizer { inner, max_len })
    }

    /// The id of a token of the vocabulary (SmolVLA's image special tokens).
    pub fn token_id(&self, token: &str) -> Option<u32> {
        self.inner.token_to_id(token)
    }

    /// Token ids of the prompt (special tokens as the tokenizer defines them), truncated to
    /// the model's `tokenizer_max_length`. Padding is not returned: padded tokens are
    /// masked out of every attention, so the model drops them.
    pub fn encode(&self, prompt: &str) -> Result<Vec<u32>> {
        let enc = self
            .inner
            .encode(prompt, true)
            .map_err(|e| ModelError::Tokenizer(format!("cannot tokenize the prompt: {e}")))?;
        let mut ids = enc.get_ids().to_vec();
        ids.truncate(self.max_len);
        Ok(ids)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn state_bins_match_numpy_digitize() {
        assert_eq!(state_bin(-1.5), -1);
        assert_eq!(state_bin(-1.0), 0);
        assert_eq!(state_bin(0.0), 128);
        assert_eq!(state_bin(0.99), 254);
        assert_eq!(state_bin(0.9922), 255);
        assert_eq!(state_bin(3.0), 255);
    }

    #[test]
    fn quantile_round_trip() {
        let n = Normalizer {
            mode: NormMode::Quantiles,
            a: vec![-2.0, 0.0],
            b: vec![2.0, 0.0],
            eps: 1e-8,
        };
        let x = [1.0f32, 0.0];
        let y = n.normalize(&x);
        // 2 * (1 - (-2)) / 4 - 1; a zero range uses eps as the denominator.
        assert_eq!(y, vec![0.5, -1.0]);
        let back = n.unnormalize(&y);
        assert!((back[0] - 1.0).abs() < 1e-6);
    }
}
