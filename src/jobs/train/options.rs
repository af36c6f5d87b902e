//! The settings of a critic training run, with the paper's defaults.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use super::optim::{AdamWConfig, Schedule};
use crate::model::critic::Ablation;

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
    /// RAC components removed (the paper's ablations) from a new critic; recorded in its
    /// `config.json`. With `init` the initial critic's own config decides (a different
    /// list is refused).
    #[serde(default)]
    pub ablate: Vec<Ablation>,
}

impl TrainOptions {
    /// The defaults of the paper and `docs/MODEL.md#relative-action-critic` (30000 steps, focal gamma 2 / alpha 0.5).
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
            ablate: Vec::new(),
        }
    }

    pub(super) fn adamw(&self) -> AdamWConfig {
        AdamWConfig {
            beta1: self.beta1,
            beta2: self.beta2,
            eps: 1e-8,
            weight_decay: self.weight_decay,
        }
    }

    pub(super) fn schedule(&self) -> Schedule {
        Schedule {
            lr: self.lr,
            min_lr: self.min_lr,
            warmup: self.warmup,
            steps: self.steps,
        }
    }

    /// The ablations, sorted and without repeats (as `config.json` lists them).
    pub(super) fn ablations(&self) -> Vec<Ablation> {
        let mut a = self.ablate.clone();
        a.sort();
        a.dedup();
        a
    }
}
