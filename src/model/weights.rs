//! Checkpoint tensors: reads `model.safetensors` once, applies LeRobot's key fallbacks and
//! hands out f32 tensors by key with the expected shape checked.
//!
//! Fallbacks (SPEC section 2): keys may lack the `model.` prefix; a missing
//! `language_model.embed_tokens` is taken from `paligemma.lm_head.weight`; both `lm_head`s
//! are otherwise skipped. Whatever the storage dtype (F32, BF16, F16), each tensor is held
//! in the dtype its [`Placement`] rule gives (f32 unless `--dtype bf16` picks it for the
//! VLM and expert matrices) on the placement's device.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};

use super::placement::Placement;
use super::{ModelError, Result};

const EMBED_KEY: &str = "paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight";
const LM_HEAD_KEY: &str = "paligemma_with_expert.paligemma.lm_head.weight";

/// The tensors of one checkpoint, keyed without the `model.` prefix.
pub struct Weights {
    map: HashMap<String, Tensor>,
    path: PathBuf,
    placement: Placement,
}

impl Weights {
    /// Reads a safetensors file into f32 CPU tensors.
    pub fn load(path: &Path) -> Result<Self> {
        Self::load_on(path, &Placement::default())
    }

    /// Reads a safetensors file, normalizes its keys and places each tensor.
    pub fn load_on(path: &Path, placement: &Placement) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|source| ModelError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let raw = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).map_err(|e| {
            ModelError::Checkpoint {
                path: path.to_path_buf(),
                msg: format!("not a readable safetensors file: {e}"),
            }
        })?;
        Self::from_tensors_on(raw, path, placement)
    }

    /// Builds f32 CPU weights from already loaded tensors (keys with or without `model.`).
    pub fn from_tensors(raw: HashMap<String, Tensor>, path: &Path) -> Result<Self> {
        Self::from_tensors_on(raw, path, &Placement::default())
    }

    /// Builds from already loaded tensors, placed by `placement`.
    pub fn from_tensors_on(
        raw: HashMap<String, Tensor>,
        path: &Path,
        placement: &Placement,
    ) -> Result<Self> {
        let mut map = HashMap::with_capacity(raw.len());
        let mut lm_head = None;
        for (key, t) in raw {
            let key = key
                .strip_prefix("model.")
                .map(str::to_string)
                .unwrap_or(key);
            if !matches!(
                t.dtype(),
                DType::F32 | DType::BF16 | DType::F16 | DType::F64
            ) {
                return Err(ModelError::Checkpoint {
                    path: path.to_path_buf(),
                    msg: format!(
                        "tensor `{key}` has dtype {:?}; expected F32 or BF16",
                        t.dtype()
                    ),
                });
            }
            if key == LM_HEAD_KEY {
                lm_head = Some(t);
            } else if !key.ends_with("lm_head.weight") {
                map.insert(key, t);
            }
        }
        if !map.contains_key(EMBED_KEY) {
            if let Some(t) = lm_head {
                map.insert(EMBED_KEY.to_string(), t);
            }
        }
        for (key, t) in map.iter_mut() {
            *t = t
                .to_dtype(placement.dtype_of(key))?
                .to_device(&placement.device)?;
        }
        Ok(Weights {
            map,
            path: path.to_path_buf(),
            placement: placement.clone(),
        })
    }

    /// Where these tensors live.
    pub fn placement(&self) -> &Placement {
        &self.placement
    }

    /// The file these weights came from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Whether a key exists.
    pub fn contains(&self, key: &str) -> bool {
        self.map.contains_key(key)
    }

    /// The shape of a tensor, or an error naming the key.
    pub fn shape(&self, key: &str) -> Result<Vec<usize>> {
        self.map
            .get(key)
            .map(|t| t.dims().to_vec())
            .ok_or_else(|| ModelError::MissingTensor {
                key: key.to_string(),
                expected: vec![],
            })
    }

    /// A tensor with exactly `shape`, or an error naming the key and the expected shape.
    pub fn get(&self, key: &str, shape: &[usize]) -> Result<Tensor> {
        let t = self.map.get(key).ok_or_else(|| ModelError::MissingTensor {
            key: key.to_string(),
            expected: shape.to_vec(),
        })?;
        if t.dims() != shape {
            return Err(ModelError::TensorShape {
                key: key.to_string(),
                expected: shape.to_vec(),
                got: t.dims().to_vec(),
            });
        }
        Ok(t.clone())
    }

    /// A fingerprint of the tensor names and shapes (FNV-1a 64, hex): identifies the
    /// architecture a critic was made for without hashing gigabytes of values.
    pub fn fingerprint(&self) -> String {
        let mut keys: Vec<(&String, &Tensor)> = self.map.iter().collect();
        keys.sort_by(|a, b| a.0.cmp(b.0));
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        let mut eat = |bytes: &[u8]| {
            for &b in bytes {
                h ^= b as u64;
                h = h.wrapping_mul(0x0100_0000_01b3);
            }
        };
        for (k, t) in keys {
            eat(k.as_bytes());
            for d in t.dims() {
                eat(&(*d as u64).to_le_bytes());
            }
        }
        format!("{h:016x}")
    }

    /// Counts `prefix.{i}.` layers present (0, 1, 2, ... without gaps).
    pub fn count_layers(&self, prefix: &str) -> usize {
        let mut n = 0;
        while self
            .map
            .keys()
            .any(|k| k.starts_with(&format!("{prefix}.{n}.")))
        {
            n += 1;
        }
        n
    }
}
