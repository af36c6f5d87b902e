//! `vla-attc train-critic` and `vla-attc eval-critic`: the Relative Action Critic trained on
//! curated preference pairs (SPEC section 3), the base model frozen.
//!
//! Data flow per step: a batch of pairs drawn from the training frames (seeded by the run
//! seed and the step, so a resumed run draws the same batches) -> grouped by frame -> each
//! frame's prefix context (prefilled once with its hidden states, frozen, cached) -> the
//! critic built from the trainable variables: the query tokens run through the frozen VLM
//! layers (the gradient reaches them through those layers), per-layer K/V, pair logits ->
//! binary focal loss -> backward -> global-norm clipping -> AdamW (warm-up, cosine decay).
//!
//! Invariants: only the critic's tensors (queries included) are variables, the base model
//! never changes; a checkpoint holds the critic (loadable by `serve --critic`), the AdamW
//! moments and the step, and `resume` continues from exactly there; held-out pairs come
//! from frames never trained on.
//!
//! AdamW is written out here (the same update as candle-nn's) because candle-nn keeps its
//! moments private, and a resumed run needs them.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context as _;
use candle_core::{DType, Device, Tensor, Var};
use rand::seq::SliceRandom as _;
use rand::{Rng as _, SeedableRng as _};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::curate::{Manifest, EXPERT_BAD, GOOD_BAD};
use super::Interrupt;
use crate::dataset::{Dataset, FeatureMap};
use crate::engine::tournament::run_tournament;
use crate::model::critic::{Critic, CriticConfig};
use crate::model::weights::Weights;
use crate::model::{LoadOptions, Policy, PrefixContext};

/// Training settings.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct TrainOptions {
    pub model: PathBuf,
    pub tokenizer: Option<PathBuf>,
    pub pairs: PathBuf,
    pub out: PathBuf,
    /// Start from this critic; `None`: a random one of width `d_model`.
    pub init: Option<PathBuf>,
    pub d_model: usize,
    pub steps: usize,
    /// Pairs per step.
    pub batch_size: usize,
    pub lr: f64,
    pub min_lr: f64,
    pub warmup: usize,
    pub weight_decay: f64,
    pub beta1: f64,
    pub beta2: f64,
    /// Largest global gradient norm (0: no clipping).
    pub clip: f64,
    pub gamma: f64,
    pub alpha: f64,
    pub checkpoint_every: usize,
    pub eval_every: usize,
    /// Fraction of frames held out for evaluation.
    pub holdout: f64,
    pub seed: u64,
    pub resume: bool,
}

impl TrainOptions {
    /// The defaults of the paper and SPEC (30000 steps, focal gamma 2 / alpha 0.5).
    pub fn new(model: PathBuf, pairs: PathBuf, out: PathBuf) -> TrainOptions {
        TrainOptions {
            model,
            tokenizer: None,
            pairs,
            out,
            init: None,
            d_model: 256,
            steps: 30_000,
            batch_size: 32,
            lr: 1e-4,
            min_lr: 1e-6,
            warmup: 500,
            weight_decay: 0.01,
            beta1: 0.9,
            beta2: 0.999,
            clip: 1.0,
            gamma: 2.0,
            alpha: 0.5,
            checkpoint_every: 1000,
            eval_every: 500,
            holdout: 0.1,
            seed: 0,
            resume: false,
        }
    }
}

/// Pairwise accuracy overall and by pair type.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct Accuracy {
    pub pairs: usize,
    pub accuracy: f64,
    pub by_type: BTreeMap<String, f64>,
    /// Mean focal loss over the pairs.
    pub loss: f64,
}

/// One logged step.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LogPoint {
    pub step: usize,
    pub loss: f64,
    pub lr: f64,
    pub grad_norm: f64,
}

/// The JSON summary of a training run (`summary.json` and stdout).
#[derive(Debug, Clone, Serialize)]
pub struct TrainSummary {
    pub out: PathBuf,
    pub steps: usize,
    pub resumed_from: Option<usize>,
    pub interrupted: bool,
    pub frames_train: usize,
    pub frames_heldout: usize,
    pub pairs_train: usize,
    pub pairs_heldout: usize,
    /// Held-out accuracy before this run's first step and after its last.
    pub heldout_before: Accuracy,
    pub heldout: Accuracy,
    /// Mean loss of the first and of the last tenth of this run's steps.
    pub loss_first: f64,
    pub loss_last: f64,
    /// The largest norm of the queries' gradient in this run (it is 0 at the very first
    /// step: the query branch's gate starts at 0), and how far the queries moved (L2)
    /// from where this run started.
    pub query_grad_norm_max: f64,
    pub query_change: f64,
    /// The whole run, and the optimizer steps alone (no loading, prefills or evaluation).
    pub seconds: f64,
    pub train_seconds: f64,
    /// Pairs per second of `train_seconds`.
    pub pairs_per_second: f64,
    pub log: Vec<LogPoint>,
    pub evals: Vec<(usize, Accuracy)>,
}

/// Every pair of a pairs directory, in memory.
pub struct PairSet {
    pub manifest: Manifest,
    /// Padded to `[n, H * max_action_dim]` on use; stored `[n, H, action_dim]`.
    a: Vec<f32>,
    b: Vec<f32>,
    pub label: Vec<f32>,
    pub frame: Vec<usize>,
    pub kind: Vec<i64>,
}

impl PairSet {
    pub fn load(dir: &Path) -> anyhow::Result<PairSet> {
        let manifest = Manifest::load(dir)?;
        let (mut a, mut b, mut label, mut frame, mut kind) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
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
        }
        anyhow::ensure!(
            label.len() == frame.len() && label.len() == kind.len(),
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
        })
    }

    pub fn len(&self) -> usize {
        self.label.len()
    }

    pub fn is_empty(&self) -> bool {
        self.label.is_empty()
    }

    /// Pairs `idx` as padded `[n, H * pd]` tensors `a`, `b` and labels `[n]`.
    fn batch(&self, idx: &[usize], pd: usize) -> anyhow::Result<(Tensor, Tensor, Tensor)> {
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

fn type_name(kind: i64) -> &'static str {
    match kind {
        EXPERT_BAD => "expert_bad",
        GOOD_BAD => "good_bad",
        _ => "other",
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
        let hash = super::model_hash(model)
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

/// The critic's tensors as trainable variables, by name.
struct Params {
    cfg: CriticConfig,
    names: Vec<String>,
    vars: Vec<Var>,
}

impl Params {
    fn load(dir: &Path, policy: &Policy) -> anyhow::Result<Params> {
        // Validates the critic against the base model.
        Critic::load(dir, policy)
            .with_context(|| format!("cannot load the critic {}", dir.display()))?;
        let cfg: CriticConfig =
            serde_json::from_str(&std::fs::read_to_string(dir.join("config.json"))?)?;
        let tensors = candle_core::safetensors::load(dir.join("model.safetensors"), &Device::Cpu)?;
        let mut names: Vec<String> = tensors.keys().cloned().collect();
        names.sort();
        let vars = names
            .iter()
            .map(|n| Var::from_tensor(&tensors[n].to_dtype(DType::F32)?))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Params { cfg, names, vars })
    }

    fn map(&self, detach: bool) -> HashMap<String, Tensor> {
        self.names
            .iter()
            .zip(&self.vars)
            .map(|(n, v)| {
                let t = v.as_tensor();
                (n.clone(), if detach { t.detach() } else { t.clone() })
            })
            .collect()
    }

    /// A critic whose tensors are the variables (gradients flow to them).
    fn critic(&self) -> anyhow::Result<Critic> {
        let w = Weights::from_tensors(self.map(false), Path::new("<training>"))?;
        Ok(Critic::from_weights(self.cfg.clone(), &w)?)
    }

    /// A critic of the current values, without gradients.
    fn frozen(&self) -> anyhow::Result<Critic> {
        let w = Weights::from_tensors(self.map(true), Path::new("<training>"))?;
        Ok(Critic::from_weights(self.cfg.clone(), &w)?)
    }

    fn queries(&self) -> anyhow::Result<Vec<f32>> {
        let i = self
            .names
            .iter()
            .position(|n| n == "queries")
            .context("no `queries` tensor")?;
        Ok(self.vars[i].as_tensor().flatten_all()?.to_vec1::<f32>()?)
    }

    /// Writes `config.json` + `model.safetensors` (a critic directory `serve` loads).
    fn save(&self, dir: &Path) -> anyhow::Result<()> {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        candle_core::safetensors::save(&self.map(true), dir.join("model.safetensors"))?;
        std::fs::write(
            dir.join("config.json"),
            serde_json::to_string_pretty(&self.cfg)?,
        )?;
        Ok(())
    }
}

/// AdamW with decoupled weight decay and bias correction (the update of candle-nn's).
struct AdamW {
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    t: usize,
}

impl AdamW {
    fn new(p: &Params) -> anyhow::Result<AdamW> {
        let zeros = |v: &Var| v.as_tensor().zeros_like();
        Ok(AdamW {
            m: p.vars
                .iter()
                .map(zeros)
                .collect::<candle_core::Result<_>>()?,
            v: p.vars
                .iter()
                .map(zeros)
                .collect::<candle_core::Result<_>>()?,
            t: 0,
        })
    }

    fn step(
        &mut self,
        p: &Params,
        grads: &[Option<Tensor>],
        lr: f64,
        o: &TrainOptions,
    ) -> anyhow::Result<()> {
        self.t += 1;
        let (b1, b2) = (o.beta1, o.beta2);
        let scale_m = 1.0 / (1.0 - b1.powi(self.t as i32));
        let scale_v = 1.0 / (1.0 - b2.powi(self.t as i32));
        for (k, var) in p.vars.iter().enumerate() {
            let Some(g) = &grads[k] else { continue };
            let m = ((&self.m[k] * b1)? + (g * (1.0 - b1))?)?;
            let v = ((&self.v[k] * b2)? + (g.sqr()? * (1.0 - b2))?)?;
            let step = ((&m * scale_m)? / ((&v * scale_v)?.sqrt()? + 1e-8)?)?;
            let theta = ((var.as_tensor() * (1.0 - lr * o.weight_decay))? - (step * lr)?)?;
            var.set(&theta)?;
            self.m[k] = m;
            self.v[k] = v;
        }
        Ok(())
    }

    fn save(&self, p: &Params, path: &Path) -> anyhow::Result<()> {
        let mut map = HashMap::new();
        for (k, n) in p.names.iter().enumerate() {
            map.insert(format!("m.{n}"), self.m[k].clone());
            map.insert(format!("v.{n}"), self.v[k].clone());
        }
        map.insert("t".into(), Tensor::new(&[self.t as i64], &Device::Cpu)?);
        candle_core::safetensors::save(&map, path)?;
        Ok(())
    }

    fn load(p: &Params, path: &Path) -> anyhow::Result<AdamW> {
        let t = candle_core::safetensors::load(path, &Device::Cpu)
            .with_context(|| format!("cannot read {}", path.display()))?;
        let get = |k: String| {
            t.get(&k)
                .cloned()
                .with_context(|| format!("{}: no `{k}`", path.display()))
        };
        Ok(AdamW {
            m: p.names
                .iter()
                .map(|n| get(format!("m.{n}")))
                .collect::<anyhow::Result<_>>()?,
            v: p.names
                .iter()
                .map(|n| get(format!("v.{n}")))
                .collect::<anyhow::Result<_>>()?,
            t: get("t".into())?.to_vec1::<i64>()?[0] as usize,
        })
    }
}

/// `softplus(x) = max(x, 0) + ln(1 + e^-|x|)`, stable for any x.
fn softplus(x: &Tensor) -> candle_core::Result<Tensor> {
    x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?
}

/// Binary focal loss per pair: with `s = z (2y - 1)`, `p_t = sigmoid(s)`,
/// `-alpha_t (1 - p_t)^gamma log p_t = alpha_t exp(-gamma softplus(s)) softplus(-s)`.
pub fn focal_loss(
    logits: &Tensor,
    labels: &Tensor,
    gamma: f64,
    alpha: f64,
) -> candle_core::Result<Tensor> {
    let sign = ((labels * 2.0)? - 1.0)?;
    let s = (logits * &sign)?;
    let alpha_t = ((labels * (2.0 * alpha - 1.0))? + (1.0 - alpha))?;
    let modulating = (softplus(&s)? * -gamma)?.exp()?;
    alpha_t * modulating * softplus(&s.neg()?)?
}

fn lr_at(step: usize, o: &TrainOptions) -> f64 {
    if step < o.warmup {
        return o.lr * (step + 1) as f64 / o.warmup as f64;
    }
    let span = o.steps.saturating_sub(o.warmup).max(1) as f64;
    let progress = ((step - o.warmup) as f64 / span).min(1.0);
    o.min_lr + 0.5 * (o.lr - o.min_lr) * (1.0 + (std::f64::consts::PI * progress).cos())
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
fn by_frame(pairs: &PairSet, idx: &[usize]) -> BTreeMap<usize, Vec<usize>> {
    let mut g: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
    for &i in idx {
        g.entry(pairs.frame[i]).or_default().push(i);
    }
    g
}

/// Pairwise accuracy (p >= 0.5 when label is 1) and focal loss of `critic` on `idx`.
pub fn evaluate(
    critic: &Critic,
    frames: &mut Frames,
    pairs: &PairSet,
    idx: &[usize],
    gamma: f64,
    alpha: f64,
) -> anyhow::Result<Accuracy> {
    let pd = critic.config().max_action_dim;
    let mut right = 0usize;
    let mut loss = 0f64;
    let mut by: BTreeMap<&'static str, (usize, usize)> = BTreeMap::new();
    for (frame, group) in by_frame(pairs, idx) {
        let (policy, ctx) = frames.context(frame)?;
        let cctx = critic.context(policy, ctx)?;
        for chunk in group.chunks(256) {
            let (a, b, y) = pairs.batch(chunk, pd)?;
            let z = critic.logits_padded(&cctx, &a, &b)?;
            loss += focal_loss(&z, &y, gamma, alpha)?
                .sum_all()?
                .to_scalar::<f32>()? as f64;
            let z = z.to_vec1::<f32>()?;
            for (k, &i) in chunk.iter().enumerate() {
                let ok = (z[k] >= 0.0) == (pairs.label[i] >= 0.5);
                right += ok as usize;
                let e = by.entry(type_name(pairs.kind[i])).or_default();
                e.0 += ok as usize;
                e.1 += 1;
            }
        }
    }
    let n = idx.len().max(1) as f64;
    Ok(Accuracy {
        pairs: idx.len(),
        accuracy: right as f64 / n,
        by_type: by
            .into_iter()
            .map(|(k, (r, t))| (k.to_string(), r as f64 / t.max(1) as f64))
            .collect(),
        loss: loss / n,
    })
}

/// What a checkpoint directory holds besides the critic.
#[derive(Debug, Serialize, Deserialize)]
struct TrainerState {
    step: usize,
    base_model_hash: String,
    options: TrainOptions,
}

fn checkpoint_dir(out: &Path, step: usize) -> PathBuf {
    out.join("checkpoints").join(format!("step-{step:07}"))
}

/// The newest checkpoint under `out`, if any.
pub fn latest_checkpoint(out: &Path) -> Option<(usize, PathBuf)> {
    std::fs::read_dir(out.join("checkpoints"))
        .ok()?
        .filter_map(|e| {
            let e = e.ok()?;
            let step = e
                .file_name()
                .to_str()?
                .strip_prefix("step-")?
                .parse()
                .ok()?;
            e.path()
                .join("trainer.json")
                .exists()
                .then(|| (step, e.path()))
        })
        .max_by_key(|(s, _)| *s)
}

/// Trains (or, with `resume`, continues) and writes the critic to `out`.
pub fn run(o: &TrainOptions, stop: &Interrupt) -> anyhow::Result<TrainSummary> {
    let start = Instant::now();
    anyhow::ensure!(o.batch_size >= 1, "--batch-size must be at least 1");
    anyhow::ensure!(o.lr > 0.0 && o.lr.is_finite(), "--lr must be > 0");
    anyhow::ensure!(
        (0.0..1.0).contains(&o.holdout),
        "--holdout must be in [0, 1)"
    );
    anyhow::ensure!((0.0..=1.0).contains(&o.alpha), "--alpha must be in 0..=1");
    anyhow::ensure!(o.gamma >= 0.0, "--gamma must be >= 0");
    let pairs = PairSet::load(&o.pairs)?;
    anyhow::ensure!(!pairs.is_empty(), "{} has no pairs", o.pairs.display());
    let mut frames = Frames::open(&o.model, o.tokenizer.clone(), &pairs.manifest)?;
    std::fs::create_dir_all(&o.out)
        .with_context(|| format!("cannot create {}", o.out.display()))?;

    let resume_from = if o.resume {
        latest_checkpoint(&o.out)
    } else {
        None
    };
    anyhow::ensure!(
        !o.resume || resume_from.is_some(),
        "--resume: no checkpoint under {}/checkpoints",
        o.out.display()
    );
    let (params, mut adam, first_step) = match &resume_from {
        Some((step, dir)) => {
            let state: TrainerState =
                serde_json::from_str(&std::fs::read_to_string(dir.join("trainer.json"))?)?;
            anyhow::ensure!(
                state.base_model_hash == pairs.manifest.base_model_hash,
                "the checkpoint {} was trained on another base model",
                dir.display()
            );
            let params = Params::load(dir, &frames.policy)?;
            let adam = AdamW::load(&params, &dir.join("optimizer.safetensors"))?;
            tracing::info!("resuming from {} (step {step})", dir.display());
            (params, adam, *step)
        }
        None => {
            let init = match &o.init {
                Some(dir) => dir.clone(),
                None => {
                    let dir = o.out.join("init");
                    Critic::write_random(&frames.policy, o.d_model, o.seed, &dir)?;
                    dir
                }
            };
            let params = Params::load(&init, &frames.policy)?;
            let adam = AdamW::new(&params)?;
            (params, adam, 0)
        }
    };

    let (_, held_frames) = split_frames(&pairs.manifest.frames, o.holdout, o.seed);
    let held: std::collections::HashSet<usize> = held_frames.iter().copied().collect();
    let (mut train_idx, mut held_idx) = (Vec::new(), Vec::new());
    for i in 0..pairs.len() {
        if held.contains(&pairs.frame[i]) {
            held_idx.push(i);
        } else {
            train_idx.push(i);
        }
    }
    anyhow::ensure!(
        !train_idx.is_empty(),
        "no training pairs left after the hold-out"
    );
    let train_by_frame = by_frame(&pairs, &train_idx);
    let train_frames: Vec<usize> = train_by_frame.keys().copied().collect();

    let heldout_before = evaluate(
        &params.frozen()?,
        &mut frames,
        &pairs,
        &held_idx,
        o.gamma,
        o.alpha,
    )?;
    let queries_start = params.queries()?;
    let q_index = params
        .names
        .iter()
        .position(|n| n == "queries")
        .context("no queries")?;
    let bar = super::progress(o.steps as u64, "train");
    bar.set_position(first_step as u64);
    let (mut log, mut evals) = (Vec::new(), Vec::new());
    let mut losses = Vec::new();
    let mut query_grad_norm_max = 0f64;
    let pd = params.cfg.max_action_dim;
    let mut step = first_step;
    let mut interrupted = false;
    let mut train_seconds = 0f64;
    while step < o.steps {
        let step_start = Instant::now();
        if stop.is_set() {
            interrupted = true;
            break;
        }
        let mut rng =
            ChaCha8Rng::seed_from_u64(o.seed ^ (step as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
        // Whole frames, so that one pass of the queries through the VLM serves all of a
        // frame's pairs: random frames, each with a random subset of its pairs.
        let mut batch: Vec<usize> = Vec::with_capacity(o.batch_size);
        while batch.len() < o.batch_size {
            let frame = train_frames[rng.random_range(0..train_frames.len())];
            let mut own = train_by_frame[&frame].clone();
            own.shuffle(&mut rng);
            own.truncate(o.batch_size - batch.len());
            batch.extend(own);
        }
        let critic = params.critic()?;
        let mut terms = Vec::new();
        for (frame, group) in by_frame(&pairs, &batch) {
            let (policy, ctx) = frames.context(frame)?;
            let cctx = critic.context(policy, ctx)?;
            let (a, b, y) = pairs.batch(&group, pd)?;
            let z = critic.logits_padded(&cctx, &a, &b)?;
            terms.push(focal_loss(&z, &y, o.gamma, o.alpha)?.sum_all()?);
        }
        let loss = (Tensor::stack(&terms, 0)?.sum_all()? / batch.len() as f64)?;
        let grads = loss.backward()?;
        let mut g: Vec<Option<Tensor>> = params
            .vars
            .iter()
            .map(|v| grads.get(v.as_tensor()).cloned())
            .collect();
        let norm = g
            .iter()
            .flatten()
            .map(|t| Ok(t.sqr()?.sum_all()?.to_scalar::<f32>()? as f64))
            .sum::<candle_core::Result<f64>>()?
            .sqrt();
        if let Some(t) = &g[q_index] {
            let n = t.sqr()?.sum_all()?.to_scalar::<f32>()?.sqrt() as f64;
            query_grad_norm_max = query_grad_norm_max.max(n);
        }
        if o.clip > 0.0 && norm > o.clip {
            let scale = o.clip / (norm + 1e-6);
            for t in g.iter_mut().flatten() {
                *t = (&*t * scale)?;
            }
        }
        let lr = lr_at(step, o);
        adam.step(&params, &g, lr, o)?;
        let l = loss.to_scalar::<f32>()? as f64;
        anyhow::ensure!(l.is_finite(), "the loss is {l} at step {step}");
        losses.push(l);
        step += 1;
        train_seconds += step_start.elapsed().as_secs_f64();
        bar.inc(1);
        if step % (o.steps / 100).max(1) == 0 || step == o.steps {
            log.push(LogPoint {
                step,
                loss: l,
                lr,
                grad_norm: norm,
            });
            bar.set_message(format!("loss {l:.4}"));
        }
        if o.eval_every > 0 && step % o.eval_every == 0 && !held_idx.is_empty() {
            let acc = evaluate(
                &params.frozen()?,
                &mut frames,
                &pairs,
                &held_idx,
                o.gamma,
                o.alpha,
            )?;
            tracing::info!(
                step,
                accuracy = acc.accuracy,
                loss = acc.loss,
                "held-out pairwise accuracy"
            );
            evals.push((step, acc));
        }
        if o.checkpoint_every > 0 && step % o.checkpoint_every == 0 {
            save_checkpoint(&params, &adam, o, &pairs.manifest, step)?;
        }
    }
    bar.finish_and_clear();
    if step > first_step && (o.checkpoint_every == 0 || step % o.checkpoint_every != 0) {
        save_checkpoint(&params, &adam, o, &pairs.manifest, step)?;
    }
    params.save(&o.out)?;
    let heldout = evaluate(
        &params.frozen()?,
        &mut frames,
        &pairs,
        &held_idx,
        o.gamma,
        o.alpha,
    )?;
    let tenth = (losses.len() / 10).max(1);
    let mean = |v: &[f64]| {
        if v.is_empty() {
            0.0
        } else {
            v.iter().sum::<f64>() / v.len() as f64
        }
    };
    let queries_end = params.queries()?;
    let query_change = queries_start
        .iter()
        .zip(&queries_end)
        .map(|(a, b)| ((a - b) as f64).powi(2))
        .sum::<f64>()
        .sqrt();
    let seconds = start.elapsed().as_secs_f64();
    let summary = TrainSummary {
        out: o.out.clone(),
        steps: step,
        resumed_from: resume_from.map(|(s, _)| s),
        interrupted,
        frames_train: train_frames.len(),
        frames_heldout: held_frames.len(),
        pairs_train: train_idx.len(),
        pairs_heldout: held_idx.len(),
        heldout_before,
        heldout,
        loss_first: mean(&losses[..tenth.min(losses.len())]),
        loss_last: mean(&losses[losses.len().saturating_sub(tenth)..]),
        query_grad_norm_max,
        query_change,
        seconds,
        train_seconds,
        pairs_per_second: (step - first_step) as f64 * o.batch_size as f64
            / train_seconds.max(1e-9),
        log,
        evals,
    };
    std::fs::write(
        o.out.join("summary.json"),
        serde_json::to_string_pretty(&summary)?,
    )?;
    Ok(summary)
}

fn save_checkpoint(
    p: &Params,
    adam: &AdamW,
    o: &TrainOptions,
    m: &Manifest,
    step: usize,
) -> anyhow::Result<()> {
    let dir = checkpoint_dir(&o.out, step);
    p.save(&dir)?;
    adam.save(p, &dir.join("optimizer.safetensors"))?;
    let state = TrainerState {
        step,
        base_model_hash: m.base_model_hash.clone(),
        options: o.clone(),
    };
    // Written last: a checkpoint without it is incomplete and ignored by --resume.
    std::fs::write(
        dir.join("trainer.json"),
        serde_json::to_string_pretty(&state)?,
    )?;
    Ok(())
}

/// What `eval-critic` reports.
#[derive(Debug, Clone, Serialize)]
pub struct EvalSummary {
    pub pairs: Accuracy,
    /// Frames, candidates per tournament, and how often the winner was a good one (half
    /// the candidates are good: `N_high` steps; half bad: `N_low` steps).
    pub tournament_frames: usize,
    pub tournament_candidates: usize,
    pub tournament_good_rate: f64,
}

/// Pairwise accuracy on every pair of `pairs_dir`, and tournaments over good and bad
/// candidates on up to `frames` of its frames.
pub fn evaluate_critic(
    model: &Path,
    tokenizer: Option<PathBuf>,
    critic_dir: &Path,
    pairs_dir: &Path,
    candidates: usize,
    frames_for_tournament: usize,
    seed: u64,
) -> anyhow::Result<EvalSummary> {
    anyhow::ensure!(candidates >= 2, "--candidates must be at least 2");
    let pairs = PairSet::load(pairs_dir)?;
    let mut frames = Frames::open(model, tokenizer, &pairs.manifest)?;
    let critic = Critic::load(critic_dir, &frames.policy)
        .with_context(|| format!("cannot load the critic {}", critic_dir.display()))?;
    let all: Vec<usize> = (0..pairs.len()).collect();
    let acc = evaluate(&critic, &mut frames, &pairs, &all, 2.0, 0.5)?;
    let (hi, lo) = *pairs
        .manifest
        .mixture
        .first()
        .context("the manifest has no mixture")?;
    let info = frames.policy.info().clone();
    let (h, pd, ad) = (info.horizon, info.max_action_dim, info.action_dim);
    let mut good_wins = 0usize;
    let chosen: Vec<usize> = pairs
        .manifest
        .frames
        .iter()
        .copied()
        .take(frames_for_tournament)
        .collect();
    let bar = super::progress(chosen.len() as u64, "tournaments");
    for (k, &frame) in chosen.iter().enumerate() {
        let mut rng =
            ChaCha8Rng::seed_from_u64(seed ^ (k as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let noise: Vec<f32> = (0..candidates * h * pd)
            .map(|_| rand_distr::Distribution::sample(&rand_distr::StandardNormal, &mut rng))
            .collect();
        let (policy, ctx) = frames.context(frame)?;
        let half = candidates / 2;
        let good = policy.sample(ctx, &noise[..half * h * pd], half, hi)?;
        let bad = policy.sample(ctx, &noise[half * h * pd..], candidates - half, lo)?;
        // Candidates in a seeded random order; `is_good[c]` says which is which.
        let mut order: Vec<(bool, usize)> = (0..half)
            .map(|i| (true, i))
            .chain((0..candidates - half).map(|i| (false, i)))
            .collect();
        order.shuffle(&mut rng);
        let chunk = |&(g, i): &(bool, usize)| -> Vec<f32> {
            let src = if g { &good } else { &bad };
            let padded = &src[i * h * pd..(i + 1) * h * pd];
            padded
                .chunks_exact(pd)
                .flat_map(|row| row[..ad].to_vec())
                .collect()
        };
        let chunks: Vec<Vec<f32>> = order.iter().map(chunk).collect();
        let cctx = critic.context(policy, ctx)?;
        let result = run_tournament(candidates, |round| {
            let a: Vec<f32> = round.iter().flat_map(|&(x, _)| chunks[x].clone()).collect();
            let b: Vec<f32> = round.iter().flat_map(|&(_, y)| chunks[y].clone()).collect();
            critic.compare(&cctx, &a, &b, round.len(), false)
        })?;
        good_wins += order[result.winner].0 as usize;
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(EvalSummary {
        pairs: acc,
        tournament_frames: chosen.len(),
        tournament_candidates: candidates,
        tournament_good_rate: good_wins as f64 / chosen.len().max(1) as f64,
    })
}
