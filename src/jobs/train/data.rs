//! The training data: every curated pair in memory ([`PairSet`]), the frozen base model
//! with each frame's prefix context prefilled once ([`Frames`]), and the split of frames
//! into training and held-out ones ([`split_frames`], recorded as [`Split`] in the
//! critic's directory so `eval-critic` and `eval-clutch` know which frames it never saw).

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use anyhow::Context as _;
use candle_core::{DType, Device, Tensor};
use rand::seq::SliceRandom as _;
use rand::SeedableRng as _;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::dataset::{Dataset, FeatureMap};
use crate::jobs::curate::Manifest;
use crate::model::{LoadOptions, Policy, PrefixContext};

/// Every pair of a pairs directory, in memory.
pub struct PairSet {
    pub manifest: Manifest,
    /// Padded to `[n, H * max_action_dim]` on use; stored `[n, H, action_dim]`.
    a: Vec<f32>,
    b: Vec<f32>,
    pub label: Vec<f32>,
    pub frame: Vec<usize>,
    pub kind: Vec<i64>,
    /// Index into the manifest's mixture.
    pub mixture: Vec<usize>,
}

impl PairSet {
    pub fn load(dir: &Path) -> anyhow::Result<PairSet> {
        let manifest = Manifest::load(dir)?;
        let (mut a, mut b, mut label, mut frame, mut kind, mut mixture) = (
            Vec::new(),
            Vec::new(),
            Vec::new(),
            Vec::new(),
            Vec::new(),
            Vec::new(),
        );
        for shard in &manifest.shards {
            let path = dir.join(&shard.file);
            let t = candle_core::safetensors::load(&path, &Device::Cpu)
                .with_context(|| format!("cannot read the shard {}", path.display()))?;
            let get = |k: &str| {
                t.get(k)
                    .with_context(|| format!("{}: no tensor `{k}`", path.display()))
            };
            let f32s = |k: &str| -> anyhow::Result<Vec<f32>> {
                Ok(get(k)?
                    .flatten_all()?
                    .to_dtype(DType::F32)?
                    .to_vec1::<f32>()?)
            };
            let i64s = |k: &str| -> anyhow::Result<Vec<i64>> { Ok(get(k)?.to_vec1::<i64>()?) };
            let want = (shard.pairs, manifest.horizon, manifest.action_dim);
            anyhow::ensure!(
                get("a")?.dims3()? == want && get("b")?.dims3()? == want,
                "{}: `a` and `b` must be {want:?}",
                path.display()
            );
            a.extend(f32s("a")?);
            b.extend(f32s("b")?);
            label.extend(f32s("label")?);
            frame.extend(i64s("frame")?.into_iter().map(|f| f as usize));
            kind.extend(i64s("pair_type")?);
            mixture.extend(i64s("mixture")?.into_iter().map(|m| m as usize));
        }
        anyhow::ensure!(
            label.len() == frame.len() && label.len() == kind.len() && label.len() == mixture.len(),
            "{}: shard columns differ in length",
            dir.display()
        );
        Ok(PairSet {
            manifest,
            a,
            b,
            label,
            frame,
            kind,
            mixture,
        })
    }

    pub fn len(&self) -> usize {
        self.label.len()
    }

    pub fn is_empty(&self) -> bool {
        self.label.is_empty()
    }

    /// Pairs `idx` as padded `[n, H * pd]` tensors `a`, `b` and labels `[n]`.
    pub(crate) fn batch(
        &self,
        idx: &[usize],
        pd: usize,
    ) -> anyhow::Result<(Tensor, Tensor, Tensor)> {
        let (h, d) = (self.manifest.horizon, self.manifest.action_dim);
        let pad = |src: &[f32]| {
            let mut out = vec![0f32; idx.len() * h * pd];
            for (k, &i) in idx.iter().enumerate() {
                let chunk = &src[i * h * d..(i + 1) * h * d];
                for t in 0..h {
                    let dst = (k * h + t) * pd;
                    out[dst..dst + d].copy_from_slice(&chunk[t * d..(t + 1) * d]);
                }
            }
            out
        };
        let n = idx.len();
        let cpu = &Device::Cpu;
        Ok((
            Tensor::from_vec(pad(&self.a), (n, h * pd), cpu)?,
            Tensor::from_vec(pad(&self.b), (n, h * pd), cpu)?,
            Tensor::from_vec(idx.iter().map(|&i| self.label[i]).collect(), n, cpu)?,
        ))
    }

    /// Pair `i`'s chunks `[H, action_dim]`.
    pub fn chunks(&self, i: usize) -> (&[f32], &[f32]) {
        let len = self.manifest.horizon * self.manifest.action_dim;
        (
            &self.a[i * len..(i + 1) * len],
            &self.b[i * len..(i + 1) * len],
        )
    }
}

/// The frozen base model and the prefix context of every frame used (built once).
pub struct Frames {
    pub policy: Policy,
    dataset: Dataset,
    cameras: Vec<(String, String)>,
    contexts: HashMap<usize, PrefixContext>,
}

impl Frames {
    pub fn open(model: &Path, tokenizer: Option<PathBuf>, m: &Manifest) -> anyhow::Result<Frames> {
        let hash = crate::jobs::model_hash(model)
            .with_context(|| format!("cannot read {}/model.safetensors", model.display()))?;
        anyhow::ensure!(
            hash == m.base_model_hash,
            "the pairs were made with another base model ({}, {}); this one is {hash}",
            m.base_model,
            m.base_model_hash
        );
        let policy = Policy::load(
            model,
            &LoadOptions {
                tokenizer,
                ..LoadOptions::default()
            },
        )
        .with_context(|| format!("cannot load the model {}", model.display()))?;
        let dataset = Dataset::open_with(&m.dataset, FeatureMap::parse(&m.renames)?)
            .with_context(|| format!("cannot open the pairs' dataset {}", m.dataset.display()))?;
        let cameras = dataset
            .feature_map()
            .resolve_cameras(&policy.info().cameras, &dataset.image_features())?;
        Ok(Frames {
            policy,
            dataset,
            cameras,
            contexts: HashMap::new(),
        })
    }

    /// The policy and frame `i`'s context with hidden states (prefilled on first use).
    pub fn context(&mut self, i: usize) -> anyhow::Result<(&Policy, &PrefixContext)> {
        if !self.contexts.contains_key(&i) {
            let obs = self.dataset.observation(i, &self.cameras)?;
            let prepared = self.policy.preprocess(&obs)?;
            let ctx = self
                .policy
                .prefill_with(&prepared, true)
                .with_context(|| format!("prefill of frame {i}"))?;
            self.contexts.insert(i, ctx);
        }
        Ok((&self.policy, &self.contexts[&i]))
    }
}

/// Frames held out: a seeded shuffle, the first `holdout` fraction (at least one when
/// there are two or more frames and `holdout > 0`).
pub fn split_frames(frames: &[usize], holdout: f64, seed: u64) -> (Vec<usize>, Vec<usize>) {
    let mut f: Vec<usize> = frames.to_vec();
    f.sort_unstable();
    f.dedup();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5EED_F4A3);
    f.shuffle(&mut rng);
    let mut n = (holdout * f.len() as f64).round() as usize;
    if holdout > 0.0 && f.len() >= 2 {
        n = n.clamp(1, f.len() - 1);
    }
    let held: Vec<usize> = f[..n].to_vec();
    let train: Vec<usize> = f[n..].to_vec();
    (train, held)
}

/// Groups pair indices by frame (ordered by frame).
pub(crate) fn by_frame(pairs: &PairSet, idx: &[usize]) -> BTreeMap<usize, Vec<usize>> {
    let mut g: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
    for &i in idx {
        g.entry(pairs.frame[i]).or_default().push(i);
    }
    g
}

/// The file in a critic's directory that records which frames trained it.
pub const SPLIT_FILE: &str = "split.json";

/// Which dataset frames a critic was trained on and which were held out (`split.json`
/// beside the critic, written by `train-critic`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Split {
    /// The pairs directory, its dataset and base model.
    pub pairs: PathBuf,
    pub dataset: PathBuf,
    pub base_model_hash: String,
    pub holdout: f64,
    pub seed: u64,
    /// Global frame indices, sorted.
    pub train_frames: Vec<usize>,
    pub heldout_frames: Vec<usize>,
}

impl Split {
    /// The split recorded in `critic_dir`, if any.
    pub fn load(critic_dir: &Path) -> anyhow::Result<Option<Split>> {
        let path = critic_dir.join(SPLIT_FILE);
        if !path.exists() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        Ok(Some(serde_json::from_str(&text).with_context(|| {
            format!("{} is not a training split", path.display())
        })?))
    }

    pub fn save(&self, critic_dir: &Path) -> anyhow::Result<()> {
        let path = critic_dir.join(SPLIT_FILE);
        std::fs::write(&path, serde_json::to_string_pretty(self)? + "\n")
            .with_context(|| format!("cannot write {}", path.display()))
    }

    /// Whether these pairs are the ones the critic was trained on (same base model and
    /// dataset, every pair's frame in the split).
    pub fn covers(&self, m: &Manifest) -> bool {
        let known: std::collections::HashSet<usize> = self
            .train_frames
            .iter()
            .chain(&self.heldout_frames)
            .copied()
            .collect();
        self.base_model_hash == m.base_model_hash
            && same_path(&self.dataset, &m.dataset)
            && m.frames.iter().all(|f| known.contains(f))
    }
}

/// Paths equal after canonicalization (or as given when either does not exist).
pub fn same_path(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(x), Ok(y)) => x == y,
        _ => a == b,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_split_is_seeded_disjoint_and_complete() {
        let frames: Vec<usize> = (0..40).map(|k| 3 * k).collect();
        let (train, held) = split_frames(&frames, 0.25, 7);
        assert_eq!(held.len(), 10);
        assert_eq!(train.len() + held.len(), 40);
        let mut all: Vec<usize> = train.iter().chain(&held).copied().collect();
        all.sort_unstable();
        assert_eq!(all, frames);
        assert_eq!(
            split_frames(&frames, 0.25, 7),
            (train.clone(), held.clone())
        );
        assert_ne!(split_frames(&frames, 0.25, 8).1, held);
        // At least one held out, at least one left to train on.
        assert_eq!(split_frames(&[1, 2], 0.01, 0).1.len(), 1);
        assert_eq!(split_frames(&[1, 2], 0.99, 0).0.len(), 1);
        assert!(split_frames(&frames, 0.0, 0).1.is_empty());
    }
}
