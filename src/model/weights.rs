//! Checkpoint tensors: indexes `model.safetensors`, applies LeRobot's key fallbacks and
//! hands out tensors by key with the expected shape checked.
//!
//! Fallbacks (`docs/MODEL.md#loader-fallbacks`): keys may lack the `model.` prefix; a missing
//! `language_model.embed_tokens` is taken from `paligemma.lm_head.weight`; both `lm_head`s
//! are otherwise skipped. Whatever the storage dtype (F32, BF16, F16), each tensor is held
//! in the dtype its [`Placement`] rule gives (f32 unless `--dtype bf16` picks it for the
//! VLM and expert matrices) on the placement's device.
//!
//! Loading from a file reads only the header up front. Each tensor is then read when asked
//! for ([`Weights::get`]), with one positioned read straight into the buffer that becomes
//! the tensor (when the stored dtype is the placed one; else into a buffer of the stored
//! dtype, converted once), and placed on the device. Nothing keeps the file's bytes: the
//! model's own layouts (transposed, stacked matrices) are built from one tensor at a time,
//! so peak memory is the loaded model plus a few tensors, not the file twice. A positioned
//! read is used rather than a memory map on purpose: a mapping's touched pages count in the
//! process's resident memory until unmapped, and releasing them (madvise) would need a
//! dependency this crate does not have; `pread` leaves them in the page cache only.

use std::collections::HashMap;
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use candle_core::{DType, Device, Tensor};
use safetensors::tensor::{Dtype as StDtype, Metadata};

use super::placement::Placement;
use super::{ModelError, Result};

const EMBED_KEY: &str = "paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight";
const LM_HEAD_KEY: &str = "paligemma_with_expert.paligemma.lm_head.weight";

/// Where one tensor of a file is.
#[derive(Debug, Clone)]
struct Entry {
    dtype: DType,
    shape: Vec<usize>,
    /// Byte range from the start of the file.
    start: u64,
    len: usize,
}

enum Source {
    /// Tensors already in memory, already placed.
    Memory(HashMap<String, Tensor>),
    /// A safetensors file, each tensor read on demand.
    File {
        file: Mutex<File>,
        index: HashMap<String, Entry>,
    },
}

/// The tensors of one checkpoint, keyed without the `model.` prefix.
pub struct Weights {
    source: Source,
    path: PathBuf,
    placement: Placement,
}

/// The key without `model.`, or `None` for a key that is skipped (an `lm_head`, kept apart
/// by the caller for the embedding fallback).
fn normalize(key: &str) -> String {
    key.strip_prefix("model.").unwrap_or(key).to_string()
}

fn dtype_of_file(d: StDtype) -> Option<DType> {
    match d {
        StDtype::F32 => Some(DType::F32),
        StDtype::BF16 => Some(DType::BF16),
        StDtype::F16 => Some(DType::F16),
        StDtype::F64 => Some(DType::F64),
        _ => None,
    }
}

/// Reads `len` bytes at `start` of `file` into a fresh `Vec<T>` (little-endian storage, as
/// safetensors writes it).
fn read_vec<T: Copy + Default>(file: &mut File, start: u64, len: usize) -> std::io::Result<Vec<T>> {
    let size = std::mem::size_of::<T>();
    debug_assert_eq!(len % size, 0);
    let mut v = vec![T::default(); len / size];
    // SAFETY: `T` is one of f32 / f64 / bf16 / f16, plain data for which every bit pattern is
    // a valid value; the byte view covers exactly the vector's initialized elements.
    let bytes = unsafe { std::slice::from_raw_parts_mut(v.as_mut_ptr() as *mut u8, len) };
    file.seek(SeekFrom::Start(start))?;
    file.read_exact(bytes)?;
    #[cfg(target_endian = "big")]
    for c in bytes.chunks_exact_mut(size) {
        c.reverse();
    }
    Ok(v)
}

impl Weights {
    /// Opens a safetensors file for f32 CPU tensors.
    pub fn load(path: &Path) -> Result<Self> {
        Self::load_on(path, &Placement::default())
    }

    /// Opens a safetensors file, reads and checks its header and normalizes its keys; the
    /// tensors are read one by one as they are asked for, each placed by `placement`.
    pub fn load_on(path: &Path, placement: &Placement) -> Result<Self> {
        let io = |source| ModelError::Io {
            path: path.to_path_buf(),
            source,
        };
        let bad = |msg: String| ModelError::Checkpoint {
            path: path.to_path_buf(),
            msg: format!("not a readable safetensors file: {msg}"),
        };
        let mut file = File::open(path).map_err(io)?;
        let file_len = file.metadata().map_err(io)?.len();
        let mut n = [0u8; 8];
        file.read_exact(&mut n)
            .map_err(|e| bad(format!("no header ({e})")))?;
        let n = u64::from_le_bytes(n);
        // safetensors' own limit on the header size.
        if n > 100_000_000 || 8 + n > file_len {
            return Err(bad(format!(
                "header length {n} for a file of {file_len} bytes"
            )));
        }
        let mut header = vec![0u8; n as usize];
        file.read_exact(&mut header).map_err(io)?;
        let meta: Metadata = serde_json::from_slice(&header).map_err(|e| bad(e.to_string()))?;
        if 8 + n + meta.data_len() as u64 != file_len {
            return Err(bad(format!(
                "the header describes {} data bytes, the file has {}",
                meta.data_len(),
                file_len - 8 - n
            )));
        }
        let data_start = 8 + n;
        let mut index = HashMap::new();
        let mut lm_head = None;
        for (key, info) in meta.tensors() {
            let key = normalize(&key);
            let dtype = dtype_of_file(info.dtype).ok_or_else(|| ModelError::Checkpoint {
                path: path.to_path_buf(),
                msg: format!(
                    "tensor `{key}` has dtype {:?}; expected F32 or BF16",
                    info.dtype
                ),
            })?;
            let (s, e) = info.data_offsets;
            let entry = Entry {
                dtype,
                shape: info.shape.clone(),
                start: data_start + s as u64,
                len: e - s,
            };
            if key == LM_HEAD_KEY {
                lm_head = Some(entry);
            } else if !key.ends_with("lm_head.weight") {
                index.insert(key, entry);
            }
        }
        if !index.contains_key(EMBED_KEY) {
            if let Some(e) = lm_head {
                index.insert(EMBED_KEY.to_string(), e);
            }
        }
        Ok(Weights {
            source: Source::File {
                file: Mutex::new(file),
                index,
            },
            path: path.to_path_buf(),
            placement: placement.clone(),
        })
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
            let key = normalize(&key);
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
            source: Source::Memory(map),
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

    fn keys(&self) -> Box<dyn Iterator<Item = &String> + '_> {
        match &self.source {
            Source::Memory(m) => Box::new(m.keys()),
            Source::File { index, .. } => Box::new(index.keys()),
        }
    }

    fn dims(&self, key: &str) -> Option<Vec<usize>> {
        match &self.source {
            Source::Memory(m) => m.get(key).map(|t| t.dims().to_vec()),
            Source::File { index, .. } => index.get(key).map(|e| e.shape.clone()),
        }
    }

    /// The number of values per stored dtype (`"F32"`, `"BF16"`, ...), over every tensor.
    pub fn stored(&self) -> std::collections::BTreeMap<String, usize> {
        let mut out = std::collections::BTreeMap::new();
        for key in self.keys() {
            let (dtype, n) = match &self.source {
                Source::Memory(m) => (m[key].dtype(), m[key].elem_count()),
                Source::File { index, .. } => {
                    let e = &index[key];
                    (e.dtype, e.shape.iter().product())
                }
            };
            *out.entry(format!("{dtype:?}").to_uppercase()).or_insert(0) += n;
        }
        out
    }

    /// The number of values over every tensor (the checkpoint's parameters).
    pub fn value_count(&self) -> usize {
        self.stored().values().sum()
    }

    /// Whether a key exists.
    pub fn contains(&self, key: &str) -> bool {
        self.dims(key).is_some()
    }

    /// The shape of a tensor, or an error naming the key.
    pub fn shape(&self, key: &str) -> Result<Vec<usize>> {
        self.dims(key).ok_or_else(|| ModelError::MissingTensor {
            key: key.to_string(),
            expected: vec![],
        })
    }

    /// A tensor with exactly `shape`, or an error naming the key and the expected shape.
    /// From a file, each call reads the tensor anew (nothing is cached).
    pub fn get(&self, key: &str, shape: &[usize]) -> Result<Tensor> {
        let dims = self.dims(key).ok_or_else(|| ModelError::MissingTensor {
            key: key.to_string(),
            expected: shape.to_vec(),
        })?;
        if dims != shape {
            return Err(ModelError::TensorShape {
                key: key.to_string(),
                expected: shape.to_vec(),
                got: dims,
            });
        }
        match &self.source {
            Source::Memory(m) => Ok(m[key].clone()),
            Source::File { file, index } => self.read(file, key, &index[key]),
        }
    }

    /// Reads one tensor of the file and places it.
    fn read(&self, file: &Mutex<File>, key: &str, e: &Entry) -> Result<Tensor> {
        let io = |source| ModelError::Io {
            path: self.path.clone(),
            source,
        };
        let want = self.placement.dtype_of(key);
        let dev = &self.placement.device;
        // On the CPU the buffer read is the tensor's storage; elsewhere it is copied to the
        // device once and freed.
        let host = if dev.is_cpu() { dev } else { &Device::Cpu };
        let mut f = file.lock().unwrap_or_else(|p| p.into_inner());
        let shape = e.shape.as_slice();
        let t = match e.dtype {
            DType::F32 => Tensor::from_vec(
                read_vec::<f32>(&mut f, e.start, e.len).map_err(io)?,
                shape,
                host,
            )?,
            DType::F64 => Tensor::from_vec(
                read_vec::<f64>(&mut f, e.start, e.len).map_err(io)?,
                shape,
                host,
            )?,
            DType::BF16 => Tensor::from_vec(
                read_vec::<half::bf16>(&mut f, e.start, e.len).map_err(io)?,
                shape,
                host,
            )?,
            DType::F16 => Tensor::from_vec(
                read_vec::<half::f16>(&mut f, e.start, e.len).map_err(io)?,
                shape,
                host,
            )?,
            other => {
                return Err(ModelError::Checkpoint {
                    path: self.path.clone(),
                    msg: format!("tensor `{key}` has dtype {other:?}"),
                })
            }
        };
        drop(f);
        Ok(t.to_dtype(want)?.to_device(dev)?)
    }

    /// A fingerprint of the tensor names and shapes (FNV-1a 64, hex): identifies the
    /// architecture a critic was made for without hashing gigabytes of values.
    pub fn fingerprint(&self) -> String {
        let mut keys: Vec<(&String, Vec<usize>)> = self
            .keys()
            .map(|k| (k, self.dims(k).unwrap_or_default()))
            .collect();
        keys.sort_by(|a, b| a.0.cmp(b.0));
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        let mut eat = |bytes: &[u8]| {
            for &b in bytes {
                h ^= b as u64;
                h = h.wrapping_mul(0x0100_0000_01b3);
            }
        };
        for (k, dims) in keys {
            eat(k.as_bytes());
            for d in dims {
                eat(&(d as u64).to_le_bytes());
            }
        }
        format!("{h:016x}")
    }

    /// Counts `prefix.{i}.` layers present (0, 1, 2, ... without gaps).
    pub fn count_layers(&self, prefix: &str) -> usize {
        let mut n = 0;
        while self
            .keys()
            .any(|k| k.starts_with(&format!("{prefix}.{n}.")))
        {
            n += 1;
        }
        n
    }
}
