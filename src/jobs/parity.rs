//! `parity`: a checkpoint's golden cases, made by LeRobot (`golden_io.safetensors` and
//! `golden_meta.json` beside the weights, as `make_tiny_pi.py` writes them), run through
//! the policy on a chosen device and precision. Every case is one full sampler run from
//! the recorded noise; the report gives max and mean |ours - LeRobot| over its actions.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use candle_core::{Device, Tensor};
use serde::Serialize;

use crate::model::{LoadOptions, Pixels, Placement, Policy, Precision, RawImage, RawObservation};

/// The golden tensors and metadata of one checkpoint directory.
pub struct Golden {
    tensors: HashMap<String, Tensor>,
    meta: serde_json::Value,
}

impl Golden {
    pub fn load(dir: &Path) -> anyhow::Result<Self> {
        let io = dir.join("golden_io.safetensors");
        let tensors = candle_core::safetensors::load(&io, &Device::Cpu)
            .with_context(|| format!("cannot read {}", io.display()))?;
        let meta = dir.join("golden_meta.json");
        let meta = serde_json::from_str(
            &std::fs::read_to_string(&meta)
                .with_context(|| format!("cannot read {}", meta.display()))?,
        )
        .with_context(|| format!("{} is not JSON", meta.display()))?;
        Ok(Golden { tensors, meta })
    }

    pub fn meta(&self) -> &serde_json::Value {
        &self.meta
    }

    pub fn get(&self, key: &str) -> anyhow::Result<&Tensor> {
        self.tensors
            .get(key)
            .with_context(|| format!("the golden file has no tensor `{key}`"))
    }

    /// Rows (observations) of the batch.
    pub fn rows(&self) -> anyhow::Result<usize> {
        Ok(self.get("in.state_raw")?.dim(0)?)
    }

    /// Row `b` of a golden tensor, flattened to f32.
    pub fn row_f32(&self, key: &str, b: usize) -> anyhow::Result<Vec<f32>> {
        Ok(self
            .get(key)?
            .get(b)?
            .flatten_all()?
            .to_dtype(candle_core::DType::F32)?
            .to_vec1()?)
    }

    pub fn row_i64(&self, key: &str, b: usize) -> anyhow::Result<Vec<i64>> {
        Ok(self.get(key)?.get(b)?.flatten_all()?.to_vec1()?)
    }

    /// A whole golden tensor, flattened to f32.
    pub fn all_f32(&self, key: &str) -> anyhow::Result<Vec<f32>> {
        Ok(self
            .get(key)?
            .flatten_all()?
            .to_dtype(candle_core::DType::F32)?
            .to_vec1()?)
    }

    /// Batch row `b` as a client sends it: uint8 HWC images, raw state, the task text.
    pub fn observation(&self, b: usize) -> anyhow::Result<RawObservation> {
        let mut images = Vec::new();
        let present = self.meta["cameras"]["present"]
            .as_array()
            .context("golden_meta.json: cameras.present is not a list")?;
        for cam in present {
            let key = cam.as_str().context("a camera key is not a string")?;
            let t = self.get(&format!("in.{key}"))?;
            let (h, w) = (t.dim(2)?, t.dim(3)?);
            let chw = self.row_f32(&format!("in.{key}"), b)?;
            let mut data = vec![0u8; h * w * 3];
            for c in 0..3 {
                for y in 0..h {
                    for x in 0..w {
                        data[(y * w + x) * 3 + c] =
                            (chw[(c * h + y) * w + x] * 255.0).round() as u8;
                    }
                }
            }
            images.push(RawImage {
                camera: key
                    .strip_prefix("observation.images.")
                    .unwrap_or(key)
                    .to_string(),
                pixels: Pixels::Rgb8 {
                    height: h as u32,
                    width: w as u32,
                    data,
                },
            });
        }
        Ok(RawObservation {
            images,
            state: self.row_f32("in.state_raw", b)?,
            instruction: self.meta["tasks"][b]
                .as_str()
                .with_context(|| format!("golden_meta.json: tasks[{b}] is not a string"))?
                .to_string(),
            token_ids: vec![],
        })
    }
}

/// One golden case: `values` normalized action values compared.
#[derive(Debug, Clone, Serialize)]
pub struct ParityCase {
    pub name: String,
    pub values: usize,
    pub max_abs: f32,
    pub mean_abs: f32,
}

/// What `parity` measured and the budget it was held to.
#[derive(Debug, Clone, Serialize)]
pub struct ParityReport {
    pub model: PathBuf,
    pub placement: String,
    pub cases: Vec<ParityCase>,
    pub budget_max: f32,
    pub budget_mean: f32,
    pub passed: bool,
}

/// The error budget of a precision against LeRobot's f32 goldens: f32 within 1e-4 (max);
/// bf16 within 5e-2 max and 1e-2 mean.
pub fn budget(precision: Precision) -> (f32, f32) {
    match precision {
        Precision::F32 => (1e-4, 1e-4),
        Precision::Bf16 => (5e-2, 1e-2),
    }
}

fn case(name: String, ours: &[f32], want: &[f32]) -> anyhow::Result<ParityCase> {
    anyhow::ensure!(
        ours.len() == want.len(),
        "{name}: {} values, the golden has {}",
        ours.len(),
        want.len()
    );
    let d: Vec<f32> = ours.iter().zip(want).map(|(a, b)| (a - b).abs()).collect();
    Ok(ParityCase {
        name,
        values: d.len(),
        max_abs: d.iter().copied().fold(0.0, f32::max),
        mean_abs: (d.iter().map(|&x| x as f64).sum::<f64>() / d.len().max(1) as f64) as f32,
    })
}

/// Runs every golden row (one sampler run from its recorded noise) and the shared-prefix
/// case (one prefill, all `ttc.noise` samples in one batch) on `placement`.
pub fn run(dir: &Path, placement: Placement) -> anyhow::Result<ParityReport> {
    let g = Golden::load(dir)?;
    let described = placement.describe();
    let precision = placement.precision;
    let policy = Policy::load(
        dir,
        &LoadOptions {
            tokenizer: None,
            placement,
        },
    )
    .with_context(|| format!("cannot load {}", dir.display()))?;
    let steps = policy.info().default_steps;
    let mut cases = Vec::new();
    for b in 0..g.rows()? {
        let obs = policy.preprocess(&g.observation(b)?)?;
        let ctx = policy.prefill(&obs)?;
        let padded = policy.sample(&ctx, &g.row_f32("in.noise", b)?, 1, steps)?;
        cases.push(case(
            format!("row {b}"),
            &policy.slice_actions(&padded, 1),
            &g.row_f32("out.actions_norm", b)?,
        )?);
    }
    if let Ok(t) = g.get("ttc.noise") {
        let n = t.dim(0)?;
        let obs = policy.preprocess(&g.observation(0)?)?;
        let ctx = policy.prefill(&obs)?;
        let out = policy.sample(&ctx, &g.all_f32("ttc.noise")?, n, steps)?;
        cases.push(case(
            format!("row 0, {n} samples on one prefix"),
            &policy.slice_actions(&out, n),
            &g.all_f32("ttc.actions_norm")?,
        )?);
    }
    let (budget_max, budget_mean) = budget(precision);
    let passed = cases
        .iter()
        .all(|c| c.max_abs <= budget_max && c.mean_abs <= budget_mean);
    Ok(ParityReport {
        model: dir.to_path_buf(),
        placement: described,
        cases,
        budget_max,
        budget_mean,
        passed,
    })
}

impl ParityReport {
    /// A table: one line per case, then the verdict.
    pub fn table(&self) -> String {
        let mut s = format!(
            "parity of {} on {} against LeRobot (budget: max {:.0e}, mean {:.0e})\n",
            self.model.display(),
            self.placement,
            self.budget_max,
            self.budget_mean
        );
        s += &format!(
            "{:<34} {:>7} {:>10} {:>10}\n",
            "case", "values", "max |d|", "mean |d|"
        );
        for c in &self.cases {
            s += &format!(
                "{:<34} {:>7} {:>10.2e} {:>10.2e}\n",
                c.name, c.values, c.max_abs, c.mean_abs
            );
        }
        s += if self.passed { "PASSED" } else { "FAILED" };
        s
    }
}
