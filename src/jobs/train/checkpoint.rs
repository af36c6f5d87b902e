//! The critic's tensors as trainable variables ([`Params`]) and checkpoints:
//! `checkpoints/step-NNNNNNN/` holds the critic (a directory `serve --critic` loads), the
//! AdamW moments and `trainer.json` (the step, the base model, the options), written last
//! so a checkpoint without it is incomplete and ignored by `--resume`.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::Context as _;
use candle_core::{DType, Device, Tensor, Var};
use serde::{Deserialize, Serialize};

use super::optim::AdamW;
use super::options::TrainOptions;
use crate::jobs::curate::Manifest;
use crate::model::critic::{Critic, CriticConfig};
use crate::model::weights::Weights;
use crate::model::Policy;

/// The critic's tensors as trainable variables, by name (sorted).
pub struct Params {
    pub cfg: CriticConfig,
    pub names: Vec<String>,
    pub vars: Vec<Var>,
}

impl Params {
    /// The critic in `dir` (checked against `policy`) as variables.
    pub fn load(dir: &Path, policy: &Policy) -> anyhow::Result<Params> {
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
    pub fn critic(&self) -> anyhow::Result<Critic> {
        let w = Weights::from_tensors(self.map(false), Path::new("<training>"))?;
        Ok(Critic::from_weights(self.cfg.clone(), &w)?)
    }

    /// A critic of the current values, without gradients.
    pub fn frozen(&self) -> anyhow::Result<Critic> {
        let w = Weights::from_tensors(self.map(true), Path::new("<training>"))?;
        Ok(Critic::from_weights(self.cfg.clone(), &w)?)
    }

    /// The index of the query tokens (`None` for a critic without them).
    pub fn queries_index(&self) -> Option<usize> {
        self.names.iter().position(|n| n == "queries")
    }

    /// The query tokens' values (empty without them).
    pub fn queries(&self) -> anyhow::Result<Vec<f32>> {
        match self.queries_index() {
            Some(i) => Ok(self.vars[i].as_tensor().flatten_all()?.to_vec1::<f32>()?),
            None => Ok(Vec::new()),
        }
    }

    /// Writes `config.json` + `model.safetensors` (a critic directory `serve` loads).
    pub fn save(&self, dir: &Path) -> anyhow::Result<()> {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        candle_core::safetensors::save(&self.map(true), dir.join("model.safetensors"))?;
        std::fs::write(
            dir.join("config.json"),
            serde_json::to_string_pretty(&self.cfg)?,
        )?;
        Ok(())
    }
}

/// What a checkpoint directory holds besides the critic.
#[derive(Debug, Serialize, Deserialize)]
pub struct TrainerState {
    pub step: usize,
    pub base_model_hash: String,
    pub options: TrainOptions,
}

impl TrainerState {
    pub fn load(dir: &Path) -> anyhow::Result<TrainerState> {
        let path = dir.join("trainer.json");
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        serde_json::from_str(&text).with_context(|| format!("{} is damaged", path.display()))
    }
}

pub fn checkpoint_dir(out: &Path, step: usize) -> PathBuf {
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

/// Writes the critic, the optimizer state and (last) `trainer.json` for `step`.
pub fn save_checkpoint(
    p: &Params,
    adam: &AdamW,
    o: &TrainOptions,
    m: &Manifest,
    step: usize,
) -> anyhow::Result<()> {
    let dir = checkpoint_dir(&o.out, step);
    p.save(&dir)?;
    adam.save(&p.names, &dir.join("optimizer.safetensors"))?;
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
