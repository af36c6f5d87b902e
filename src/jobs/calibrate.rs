//! `vla-attc calibrate`: the distribution of the clutch's uncertainty `U_t` on a dataset.
//!
//! For each chosen frame: one prefill, two samples with `steps` Euler steps from a seeded
//! noise, their DTW on the normalized real action dims (exactly the value AUTO compares
//! with its threshold), then the 101 percentiles of all of them (`docs/FORMATS.md#calibration-file`).
//!
//! Invariant: the same model, dataset, frames, steps and seed give the same file.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context as _;
use serde::Serialize;

use super::Interrupt;
use crate::engine::{
    ActRequest, Caller, ClutchMode, ClutchOptions, NoiseSpec, PlainNames, Selector,
};
use crate::method::calibration::Calibration;
use crate::telemetry::Frontend;

/// What to calibrate.
#[derive(Debug, Clone)]
pub struct CalibrateOptions {
    pub model: PathBuf,
    pub tokenizer: Option<PathBuf>,
    /// Device and precision of the model.
    pub placement: crate::model::Placement,
    pub dataset: PathBuf,
    /// `dataset_feature=checkpoint_name` renames.
    pub renames: Vec<String>,
    pub out: PathBuf,
    /// Frames to use, spread evenly over the dataset; `None`: every frame.
    pub frames: Option<usize>,
    /// Euler steps per sample; `None`: the model's default.
    pub steps: Option<usize>,
    pub seed: u64,
}

/// The machine-readable summary of a run.
#[derive(Debug, Clone, Serialize)]
pub struct CalibrateSummary {
    pub out: PathBuf,
    pub model: String,
    pub frames: usize,
    pub frames_planned: usize,
    pub interrupted: bool,
    pub steps: u32,
    pub p50: f32,
    pub p80: f32,
    pub p90: f32,
    pub seconds: f64,
}

/// Frame indices: `n` spread evenly over `len` (all when `n >= len`).
pub fn spread(len: usize, n: Option<usize>) -> Vec<usize> {
    let n = n.unwrap_or(len).min(len);
    (0..n).map(|k| k * len / n.max(1)).collect()
}

/// The model's identity in output files: its directory and weights hash.
pub fn model_identity(dir: &Path) -> anyhow::Result<String> {
    let hash = super::model_hash(dir)
        .with_context(|| format!("cannot read {}/model.safetensors", dir.display()))?;
    Ok(format!("{} ({hash})", dir.display()))
}

/// Runs the calibration and writes `opts.out`; on interrupt, writes what was measured.
pub async fn run(opts: &CalibrateOptions, stop: &Interrupt) -> anyhow::Result<CalibrateSummary> {
    let start = Instant::now();
    let model = model_identity(&opts.model)?;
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
        false,
    )
    .await?;
    let steps = opts.steps.unwrap_or(info.default_steps);
    let frames = spread(dataset.len(), opts.frames);
    let bar = super::progress(frames.len() as u64, "calibrate");
    let mut values = Vec::with_capacity(frames.len());
    for (k, &i) in frames.iter().enumerate() {
        if stop.is_set() {
            break;
        }
        let obs = dataset
            .observation(i, &cameras)
            .with_context(|| format!("frame {i}"))?;
        let clutch = ClutchOptions {
            num_candidates: 2,
            selector: Selector::Medoid,
            num_steps: steps,
            ..ClutchOptions::mode(ClutchMode::Always)
        };
        let noise = NoiseSpec::Seed(opts.seed.wrapping_add(k as u64));
        let req = ActRequest::new(obs, clutch, noise, false, &engine, &PlainNames)
            .with_context(|| format!("frame {i}"))?;
        let acted = engine
            .act(req, &Caller::of(Frontend::Job))
            .await
            .with_context(|| format!("frame {i}"))?;
        values.push(acted.deliberation.uncertainty);
        bar.set_message(format!("U {:.4}", acted.deliberation.uncertainty));
        bar.inc(1);
    }
    bar.finish();
    anyhow::ensure!(
        !values.is_empty(),
        "interrupted before the first frame: nothing written"
    );
    let steps = u32::try_from(steps).unwrap_or(u32::MAX);
    let cal = Calibration::from_samples(&values, steps, model.clone())?;
    cal.save(&opts.out)
        .with_context(|| format!("cannot write {}", opts.out.display()))?;
    Ok(CalibrateSummary {
        out: opts.out.clone(),
        model,
        frames: values.len(),
        frames_planned: frames.len(),
        interrupted: values.len() < frames.len(),
        steps,
        p50: cal.threshold_at(50.0),
        p80: cal.threshold_at(80.0),
        p90: cal.threshold_at(90.0),
        seconds: start.elapsed().as_secs_f64(),
    })
}
