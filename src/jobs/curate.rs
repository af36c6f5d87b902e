//! `vla-attc curate`: automated action preference pairs (the paper's "Automated Action
//! Preference Pair Curation", `docs/FORMATS.md#preference-pairs`).
//!
//! For each chosen frame: one prefill; for each `<N_high, N_low>` of the mixture, a good
//! chunk (`N_high` Euler steps) and a bad one (`N_low` steps) from the same noise; the
//! dataset's expert chunk `actions[t : t+H]` (padded as LeRobot pads at an episode's end).
//! Pairs, in this order per frame and mixture element: `(expert, bad, 1)`,
//! `(bad, expert, 0)`, `(good, bad, 1)`, `(bad, good, 0)` -- a label of 1 says `a` is better.
//! Chunks are normalized (the critic's space), real action dims, `[H, action_dim]`.
//!
//! Cross-noise pairs (`cross_noises` = K > 0, beyond the paper): a good and a bad chunk of
//! one noise differ only by the step count, so a critic trained on them alone learns what
//! differs *within* a noise and fails *between* noises, which is what a tournament over
//! independent candidates asks. So per frame and mixture element K more noises are drawn
//! (one batch of K for `N_high`, one for `N_low`, rows `j` sharing noise `j`); with the
//! pair's own noise as noise 0 that gives goods `g_0..g_K` and bads `b_0..b_K`, and the
//! pairs (after the four above) `(g_j, b_{j+1 mod K+1})` (`cross_good_bad`, K+1 of them)
//! and `(expert, b_j)` for `j = 1..=K` (`cross_expert_bad`), each followed by its mirror.
//!
//! Output directory: `pairs-NNNNN.safetensors` shards of `shard_frames` frames each
//! (tensors `a`, `b` `[n, H, action_dim]` f32, `label` `[n]` f32, `episode` and `frame`
//! `[n]` i64 (the frame reference: episode index and global frame index), `pair_type` `[n]`
//! i64 (0 expert-bad, 1 good-bad, 2 cross-noise good-bad, 3 expert vs a cross-noise bad),
//! `mirrored` `[n]` i64, `mixture` `[n]` i64 (index into
//! the manifest's mixture), `expert_pad` `[n, H]` u8 (1 where the expert chunk is padding)),
//! and `manifest.json`.
//!
//! Invariants: deterministic for a seed (each frame's noise comes from the seed, the frame
//! and the mixture element, not from the order of work); a shard is written whole (temporary
//! file, then rename) before the manifest lists it; a run on a directory with a manifest
//! continues after its last shard, and refuses if the settings differ (naming the setting).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context as _;
use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use super::calibrate::spread;
use super::Interrupt;
use crate::engine::{Caller, ContextId, NoiseSpec, PlainNames, PrefillRequest, SampleRequest};
use crate::model::processor::Normalizers;

/// The mixture of the paper: `<10, 3>` and `<9, 2>`.
pub const DEFAULT_MIXTURE: [(usize, usize); 2] = [(10, 3), (9, 2)];
/// The manifest's file name.
pub const MANIFEST: &str = "manifest.json";
const FORMAT: &str = "vla-attc-preference-pairs";

/// Pair types (`pair_type`).
pub const EXPERT_BAD: i64 = 0;
pub const GOOD_BAD: i64 = 1;
/// A good chunk of one noise against a bad chunk of another.
pub const CROSS_GOOD_BAD: i64 = 2;
/// The expert chunk against a bad chunk of one of the extra noises.
pub const CROSS_EXPERT_BAD: i64 = 3;

/// Extra noises per frame and mixture element for the cross-noise pairs, by default.
/// Chosen by measurement on the fixtures (see `docs` in the final report of issue 17): 0
/// leaves tournaments near chance between noises; 2 lifts them to the same level as the
/// pairwise accuracy at about 1.6 times the curation cost of 0.
pub const DEFAULT_CROSS_NOISES: usize = 2;

/// The name of a pair type in manifests and reports.
pub fn pair_type_name(kind: i64) -> &'static str {
    match kind {
        EXPERT_BAD => "expert_bad",
        GOOD_BAD => "good_bad",
        CROSS_GOOD_BAD => "cross_good_bad",
        CROSS_EXPERT_BAD => "cross_expert_bad",
        _ => "other",
    }
}

/// Whether pairs of this type compare chunks from different noises.
pub fn is_cross_noise(kind: i64) -> bool {
    kind == CROSS_GOOD_BAD || kind == CROSS_EXPERT_BAD
}

/// What to curate.
#[derive(Debug, Clone)]
pub struct CurateOptions {
    pub model: PathBuf,
    pub tokenizer: Option<PathBuf>,
    /// Device and precision of the model.
    pub placement: crate::model::Placement,
    pub dataset: PathBuf,
    pub renames: Vec<String>,
    pub out: PathBuf,
    /// Frames, spread evenly over the dataset; `None`: every frame.
    pub frames: Option<usize>,
    /// `<N_high, N_low>` pairs of Euler steps.
    pub mixture: Vec<(usize, usize)>,
    pub seed: u64,
    /// Frames per shard.
    pub shard_frames: usize,
    /// Extra noises per frame and mixture element for cross-noise pairs (0: the paper's
    /// pairs only).
    pub cross_noises: usize,
}

/// One written shard.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Shard {
    pub file: String,
    /// Positions `[from, to)` in the manifest's frame list.
    pub frames: (usize, usize),
    pub pairs: usize,
}

/// `manifest.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub version: u32,
    /// The base model's directory and `sha256:` of its weights.
    pub base_model: String,
    pub base_model_hash: String,
    pub dataset: PathBuf,
    pub renames: Vec<String>,
    pub mixture: Vec<(usize, usize)>,
    pub seed: u64,
    /// Extra noises per frame and mixture element for the cross-noise pairs (absent in
    /// manifests written before they existed: 0).
    #[serde(default)]
    pub cross_noises: usize,
    pub horizon: usize,
    pub action_dim: usize,
    pub state_dim: usize,
    pub shard_frames: usize,
    /// Global frame indices, in order; shards cover consecutive runs of them.
    pub frames: Vec<usize>,
    pub shards: Vec<Shard>,
    /// Pairs written, in total and by type (`expert_bad`, `good_bad`, `cross_good_bad`,
    /// `cross_expert_bad`; `mirrored` counts the mirrored copies among them).
    pub pairs: usize,
    pub pairs_by_type: BTreeMap<String, usize>,
    /// Every frame is in a shard.
    pub complete: bool,
}

impl Manifest {
    pub fn load(dir: &Path) -> anyhow::Result<Manifest> {
        let path = dir.join(MANIFEST);
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        let m: Manifest = serde_json::from_str(&text)
            .with_context(|| format!("{} is not a pairs manifest", path.display()))?;
        anyhow::ensure!(
            m.format == FORMAT,
            "{}: format is `{}`, expected `{FORMAT}`",
            path.display(),
            m.format
        );
        Ok(m)
    }

    fn save(&self, dir: &Path) -> anyhow::Result<()> {
        let json = serde_json::to_string_pretty(self).expect("the manifest serializes");
        write_atomic(&dir.join(MANIFEST), json.as_bytes())
    }

    /// The first setting where `self` (on disk) and `new` differ.
    fn mismatch(&self, new: &Manifest) -> Option<&'static str> {
        [
            (
                "base model weights (sha256)",
                self.base_model_hash != new.base_model_hash,
            ),
            ("--dataset", self.dataset != new.dataset),
            ("--rename", self.renames != new.renames),
            ("--mixture", self.mixture != new.mixture),
            ("--seed", self.seed != new.seed),
            ("--cross-noises", self.cross_noises != new.cross_noises),
            ("--frames", self.frames != new.frames),
            ("--shard-frames", self.shard_frames != new.shard_frames),
        ]
        .into_iter()
        .find_map(|(name, differs)| differs.then_some(name))
    }
}

/// The summary of a run.
#[derive(Debug, Clone, Serialize)]
pub struct CurateSummary {
    pub out: PathBuf,
    pub frames: usize,
    pub frames_done: usize,
    /// Frames done in this run (the rest were in shards of an earlier run).
    pub frames_this_run: usize,
    pub pairs: usize,
    pub shards: usize,
    pub complete: bool,
    pub interrupted: bool,
    pub seconds: f64,
}

fn write_atomic(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot write {}", path.display()))
}

/// The noise seed of frame `frame` (global index), mixture element `m` (splitmix64 of both
/// and the run seed): the good and the bad chunk of a pair share it.
pub fn noise_seed(seed: u64, frame: usize, m: usize) -> u64 {
    splitmix(seed ^ (frame as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ ((m as u64) << 56))
}

/// The seed of the extra noises of frame `frame`, mixture element `m` (the cross-noise
/// pairs): row `j` of its stream is noise `j + 1`.
pub fn cross_noise_seed(seed: u64, frame: usize, m: usize) -> u64 {
    noise_seed(seed ^ 0xC505_5A17_0000_0000, frame, m)
}

fn splitmix(z: u64) -> u64 {
    let mut z = z;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The pairs of one shard, column by column.
#[derive(Default)]
struct Columns {
    a: Vec<f32>,
    b: Vec<f32>,
    label: Vec<f32>,
    episode: Vec<i64>,
    frame: Vec<i64>,
    pair_type: Vec<i64>,
    mirrored: Vec<i64>,
    mixture: Vec<i64>,
    expert_pad: Vec<u8>,
}

impl Columns {
    #[allow(clippy::too_many_arguments)]
    fn push(
        &mut self,
        a: &[f32],
        b: &[f32],
        label: f32,
        episode: i64,
        frame: usize,
        pair_type: i64,
        mirrored: bool,
        mixture: usize,
        pad: &[u8],
    ) {
        self.a.extend_from_slice(a);
        self.b.extend_from_slice(b);
        self.label.push(label);
        self.episode.push(episode);
        self.frame.push(frame as i64);
        self.pair_type.push(pair_type);
        self.mirrored.push(mirrored as i64);
        self.mixture.push(mixture as i64);
        self.expert_pad.extend_from_slice(pad);
    }

    fn len(&self) -> usize {
        self.label.len()
    }

    fn save(&self, path: &Path, horizon: usize, dim: usize) -> anyhow::Result<()> {
        let n = self.len();
        let cpu = &Device::Cpu;
        let t = |r: candle_core::Result<Tensor>| r.context("cannot build a shard tensor");
        let map: std::collections::HashMap<String, Tensor> = [
            ("a", t(Tensor::from_slice(&self.a, (n, horizon, dim), cpu))?),
            ("b", t(Tensor::from_slice(&self.b, (n, horizon, dim), cpu))?),
            ("label", t(Tensor::from_slice(&self.label, n, cpu))?),
            ("episode", t(Tensor::from_slice(&self.episode, n, cpu))?),
            ("frame", t(Tensor::from_slice(&self.frame, n, cpu))?),
            ("pair_type", t(Tensor::from_slice(&self.pair_type, n, cpu))?),
            ("mirrored", t(Tensor::from_slice(&self.mirrored, n, cpu))?),
            ("mixture", t(Tensor::from_slice(&self.mixture, n, cpu))?),
            (
                "expert_pad",
                t(Tensor::from_slice(&self.expert_pad, (n, horizon), cpu))?,
            ),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        let tmp = path.with_extension("tmp");
        candle_core::safetensors::save(&map, &tmp)
            .with_context(|| format!("cannot write {}", tmp.display()))?;
        std::fs::rename(&tmp, path).with_context(|| format!("cannot write {}", path.display()))
    }
}

/// Curates pairs into `opts.out`, continuing an earlier run there.
pub async fn run(opts: &CurateOptions, stop: &Interrupt) -> anyhow::Result<CurateSummary> {
    let start = Instant::now();
    anyhow::ensure!(
        !opts.mixture.is_empty(),
        "--mixture needs at least one N_HIGH:N_LOW"
    );
    for &(hi, lo) in &opts.mixture {
        anyhow::ensure!(
            (1..=100).contains(&hi) && (1..=100).contains(&lo) && hi > lo,
            "--mixture {hi}:{lo}: steps must be in 1..=100 with N_HIGH > N_LOW"
        );
    }
    anyhow::ensure!(opts.shard_frames >= 1, "--shard-frames must be at least 1");
    let hash = super::model_hash(&opts.model)
        .with_context(|| format!("cannot read {}/model.safetensors", opts.model.display()))?;
    let super::Opened {
        engine,
        info,
        dataset,
        cameras,
    } = super::open(
        &opts.model,
        crate::model::LoadOptions {
            tokenizer: opts.tokenizer.clone(),
            placement: opts.placement.clone(),
        },
        &opts.dataset,
        &opts.renames,
        true,
    )
    .await?;
    let norms = Normalizers::load(&opts.model, info.state_dim, info.action_dim)
        .with_context(|| format!("cannot load the normalizers of {}", opts.model.display()))?;
    let (h, d) = (info.horizon, info.action_dim);

    let fresh = Manifest {
        format: FORMAT.into(),
        version: 1,
        base_model: opts.model.display().to_string(),
        base_model_hash: hash,
        dataset: opts.dataset.clone(),
        renames: opts.renames.clone(),
        mixture: opts.mixture.clone(),
        seed: opts.seed,
        cross_noises: opts.cross_noises,
        horizon: h,
        action_dim: d,
        state_dim: info.state_dim,
        shard_frames: opts.shard_frames,
        frames: spread(dataset.len(), opts.frames),
        shards: Vec::new(),
        pairs: 0,
        pairs_by_type: BTreeMap::new(),
        complete: false,
    };
    std::fs::create_dir_all(&opts.out)
        .with_context(|| format!("cannot create {}", opts.out.display()))?;
    let mut manifest = if opts.out.join(MANIFEST).exists() {
        let old = Manifest::load(&opts.out)?;
        if let Some(setting) = old.mismatch(&fresh) {
            anyhow::bail!(
                "{} holds pairs made with another {setting}; use another --out or the same settings",
                opts.out.display()
            );
        }
        old
    } else {
        fresh
    };
    let done_before: usize = manifest.shards.last().map_or(0, |s| s.frames.1);
    let total = manifest.frames.len();
    let bar = super::progress(total as u64, "curate");
    bar.set_position(done_before as u64);
    let caller = Caller::default();
    let mut pos = done_before;
    let mut interrupted = false;
    while pos < total {
        let end = (pos + opts.shard_frames).min(total);
        let mut cols = Columns::default();
        for k in pos..end {
            if stop.is_set() {
                interrupted = true;
                break;
            }
            let i = manifest.frames[k];
            let frame = dataset.frame_no_images(i)?;
            let (expert_raw, pad) = dataset.action_chunk(i, h)?;
            let expert = norms.action.normalize(&expert_raw);
            let pad: Vec<u8> = pad.iter().map(|&p| p as u8).collect();
            let no_pad = vec![0u8; h];
            let obs = dataset
                .observation(i, &cameras)
                .with_context(|| format!("frame {i}"))?;
            let req = PrefillRequest::new(obs, engine.info(), &PlainNames)
                .with_context(|| format!("frame {i}"))?;
            let ctx = engine
                .prefill(req, &caller)
                .await
                .with_context(|| format!("frame {i}"))?;
            for (m, &(hi, lo)) in manifest.mixture.iter().enumerate() {
                let noise = noise_seed(manifest.seed, i, m);
                // `n` draws of `steps` Euler steps from the frame's context.
                let draw = |n: usize, steps: usize, seed: u64| {
                    let engine = engine.clone();
                    let id = ctx.context_id.clone();
                    let caller = caller.clone();
                    async move {
                        let req = SampleRequest::new(
                            id,
                            n,
                            steps,
                            NoiseSpec::Seed(seed),
                            engine.info(),
                            &PlainNames,
                        )?;
                        engine
                            .sample(req, &caller)
                            .await
                            .map(|s| s.normalized.values)
                    }
                };
                let good = draw(1, hi, noise)
                    .await
                    .with_context(|| format!("frame {i}"))?;
                let bad = draw(1, lo, noise)
                    .await
                    .with_context(|| format!("frame {i}"))?;
                let ep = frame.episode;
                let mut pair = |a: &[f32], b: &[f32], kind, pad: &[u8]| {
                    cols.push(a, b, 1.0, ep, i, kind, false, m, pad);
                    cols.push(b, a, 0.0, ep, i, kind, true, m, pad);
                };
                pair(&expert, &bad, EXPERT_BAD, &pad);
                pair(&good, &bad, GOOD_BAD, &no_pad);
                let k = manifest.cross_noises;
                if k > 0 {
                    let cross = cross_noise_seed(manifest.seed, i, m);
                    let goods = draw(k, hi, cross)
                        .await
                        .with_context(|| format!("frame {i}"))?;
                    let bads = draw(k, lo, cross)
                        .await
                        .with_context(|| format!("frame {i}"))?;
                    // Noise 0 is the pair's own; noise j >= 1 is row j - 1 of the extra draw.
                    let len = h * d;
                    let g: Vec<&[f32]> = std::iter::once(&good[..])
                        .chain(goods.chunks_exact(len))
                        .collect();
                    let b: Vec<&[f32]> = std::iter::once(&bad[..])
                        .chain(bads.chunks_exact(len))
                        .collect();
                    for (j, good_j) in g.iter().enumerate() {
                        pair(good_j, b[(j + 1) % b.len()], CROSS_GOOD_BAD, &no_pad);
                    }
                    for bad_j in &b[1..] {
                        pair(&expert, bad_j, CROSS_EXPERT_BAD, &pad);
                    }
                }
            }
            if let Ok(id) = ContextId::new(ctx.context_id, &PlainNames) {
                let _ = engine.release(&id, &caller).await;
            }
            bar.inc(1);
        }
        if interrupted {
            // The shard in progress is dropped; a rerun redoes it.
            break;
        }
        let file = format!("pairs-{:05}.safetensors", manifest.shards.len());
        cols.save(&opts.out.join(&file), h, d)?;
        let n = cols.len();
        manifest.shards.push(Shard {
            file,
            frames: (pos, end),
            pairs: n,
        });
        manifest.pairs += n;
        for kind in [EXPERT_BAD, GOOD_BAD, CROSS_GOOD_BAD, CROSS_EXPERT_BAD] {
            let count = cols.pair_type.iter().filter(|&&t| t == kind).count();
            if count > 0 || kind <= GOOD_BAD {
                *manifest
                    .pairs_by_type
                    .entry(pair_type_name(kind).into())
                    .or_default() += count;
            }
        }
        *manifest.pairs_by_type.entry("mirrored".into()).or_default() +=
            cols.mirrored.iter().filter(|&&m| m == 1).count();
        manifest.complete = end == total;
        manifest.save(&opts.out)?;
        pos = end;
    }
    if total == 0 {
        manifest.complete = true;
        manifest.save(&opts.out)?;
    }
    bar.finish();
    Ok(CurateSummary {
        out: opts.out.clone(),
        frames: total,
        frames_done: pos,
        frames_this_run: pos - done_before,
        pairs: manifest.pairs,
        shards: manifest.shards.len(),
        complete: manifest.complete,
        interrupted,
        seconds: start.elapsed().as_secs_f64(),
    })
}
