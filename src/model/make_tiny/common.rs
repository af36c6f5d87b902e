//! What every family's `make-tiny` writer shares: the options and presets, the declared
//! features, the seeded weight generator, and the processor JSON / stats files.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde_json::json;

use crate::model::{ModelError, PolicyKind, Result};

/// Size presets.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Preset {
    /// PI: the fixture-sized `dummy` Gemma (64 wide, 4 deep) with a 32-wide SigLIP.
    /// SmolVLA: the dims of the `tiny_smolvla` fixture.
    Tiny,
    /// PI0 proportions at 1/4 width and 1/3 depth (`docs/MODEL.md#bench-preset`): the
    /// performance yardstick. SmolVLA: smolvla_base's proportions at half width and depth.
    Bench,
    /// The real PI0 shapes (SigLIP So400m, Gemma 2B VLM, Gemma 300M expert, the full
    /// 257152-token vocabulary; about 3.5B parameters) with random weights, stored as
    /// bf16 (7 GB): for GPU timing, not for this repository's tests. SmolVLA: the shapes
    /// of lerobot/smolvla_base (about 450M parameters, 0.9 GB in bf16).
    Full,
}

impl std::str::FromStr for Preset {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "tiny" => Ok(Preset::Tiny),
            "bench" => Ok(Preset::Bench),
            "full" => Ok(Preset::Full),
            other => Err(format!(
                "unknown preset `{other}` (expected tiny, bench or full)"
            )),
        }
    }
}

/// What to write.
#[derive(Debug, Clone)]
pub struct MakeTinyOptions {
    pub kind: PolicyKind,
    pub preset: Preset,
    pub seed: u64,
    pub out: PathBuf,
}

/// PI's state and action dims.
pub const STATE_DIM: usize = 8;
pub const ACTION_DIM: usize = 7;
/// PI's cameras.
pub const CAMERAS: [&str; 2] = ["base_0_rgb", "left_wrist_0_rgb"];
/// The cameras of LeRobot's LIBERO environment (`agentview_image` -> `image`,
/// `robot0_eye_in_hand_image` -> `image2`), as a `pi0_libero`-style checkpoint declares them.
pub const LIBERO_CAMERAS: [&str; 2] = ["image", "image2"];
/// SmolVLA's cameras, state and action dims: lerobot/smolvla_base's (SO-100 data).
pub const SMOLVLA_CAMERAS: [&str; 3] = ["camera1", "camera2", "camera3"];
pub const SMOLVLA_STATE_DIM: usize = 6;
pub const SMOLVLA_ACTION_DIM: usize = 6;
pub(super) const MAX_DIM: usize = 32;
pub(super) const IMAGE: usize = 224;

/// The features a checkpoint declares (`config.json`'s input and output features).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Features {
    /// Camera names (`observation.images.<name>`). `config.json` lists them sorted by
    /// name (serde_json's maps are sorted), and the loader takes cameras in config order.
    pub cameras: Vec<String>,
    /// The declared resolution of every camera (`[3, image, image]`).
    pub image: usize,
    pub state_dim: usize,
    pub action_dim: usize,
}

impl Features {
    /// A family's default features: PI [`CAMERAS`] at 224, state 8, actions 7; SmolVLA
    /// [`SMOLVLA_CAMERAS`] at 256, state 6, actions 6 (lerobot/smolvla_base's).
    pub fn default_for(kind: PolicyKind) -> Self {
        match kind {
            PolicyKind::Pi0 | PolicyKind::Pi05 => Features {
                cameras: CAMERAS.iter().map(|c| c.to_string()).collect(),
                image: IMAGE,
                state_dim: STATE_DIM,
                action_dim: ACTION_DIM,
            },
            PolicyKind::SmolVla => Features {
                cameras: SMOLVLA_CAMERAS.iter().map(|c| c.to_string()).collect(),
                image: 256,
                state_dim: SMOLVLA_STATE_DIM,
                action_dim: SMOLVLA_ACTION_DIM,
            },
        }
    }

    /// LIBERO's features for a family: [`LIBERO_CAMERAS`], state 8, actions 7.
    pub fn libero(kind: PolicyKind) -> Self {
        Features {
            cameras: LIBERO_CAMERAS.iter().map(|c| c.to_string()).collect(),
            state_dim: 8,
            action_dim: 7,
            ..Features::default_for(kind)
        }
    }
}

pub(super) struct Gen {
    pub(super) rng: ChaCha8Rng,
    pub(super) map: HashMap<String, Tensor>,
}

impl Gen {
    pub(super) fn normal(&mut self, n: usize, std: f32) -> Vec<f32> {
        (0..n)
            .map(|_| {
                let z: f32 = StandardNormal.sample(&mut self.rng);
                z * std
            })
            .collect()
    }

    pub(super) fn put(&mut self, key: &str, shape: &[usize], data: Vec<f32>) -> Result<()> {
        let t = Tensor::from_vec(data, shape, &Device::Cpu)?;
        self.map.insert(format!("model.{key}"), t);
        Ok(())
    }

    /// A `[out, in]` matrix N(0, 1/in).
    pub(super) fn matrix(&mut self, key: &str, out: usize, input: usize) -> Result<()> {
        let v = self.normal(out * input, 1.0 / (input as f32).sqrt());
        self.put(&format!("{key}.weight"), &[out, input], v)
    }

    pub(super) fn vector(&mut self, key: &str, n: usize) -> Result<()> {
        let v = self.normal(n, 0.1);
        self.put(key, &[n], v)
    }

    pub(super) fn linear(&mut self, key: &str, out: usize, input: usize) -> Result<()> {
        self.matrix(key, out, input)?;
        self.vector(&format!("{key}.bias"), out)
    }

    /// A norm scale `1 + 0.1·N(0, 1)` (LayerNorm, Llama's RMSNorm).
    pub(super) fn scale(&mut self, key: &str, n: usize) -> Result<()> {
        let w: Vec<f32> = self.normal(n, 0.1).iter().map(|x| 1.0 + x).collect();
        self.put(key, &[n], w)
    }

    /// A LayerNorm: scale `1 + 0.1·N`, bias `0.1·N`.
    pub(super) fn layer_norm(&mut self, key: &str, n: usize) -> Result<()> {
        self.scale(&format!("{key}.weight"), n)?;
        self.vector(&format!("{key}.bias"), n)
    }

    /// Every tensor to bf16 (the full presets: halves the file; the loader converts per
    /// --dtype).
    pub(super) fn store_bf16(&mut self) -> Result<()> {
        for t in self.map.values_mut() {
            *t = t.to_dtype(candle_core::DType::BF16)?;
        }
        Ok(())
    }

    pub(super) fn gemma(
        &mut self,
        prefix: &str,
        d: (usize, usize, usize, usize),
        heads: usize,
        ada: bool,
    ) -> Result<()> {
        let (w, depth, mlp, hd) = d;
        let norm = |g: &mut Gen, key: String| -> Result<()> {
            if ada {
                g.linear(&format!("{key}.dense"), 3 * w, w)
            } else {
                g.vector(&format!("{key}.weight"), w)
            }
        };
        for i in 0..depth {
            let l = format!("{prefix}.layers.{i}");
            norm(self, format!("{l}.input_layernorm"))?;
            norm(self, format!("{l}.post_attention_layernorm"))?;
            self.matrix(&format!("{l}.self_attn.q_proj"), heads * hd, w)?;
            self.matrix(&format!("{l}.self_attn.k_proj"), hd, w)?;
            self.matrix(&format!("{l}.self_attn.v_proj"), hd, w)?;
            self.matrix(&format!("{l}.self_attn.o_proj"), w, heads * hd)?;
            self.matrix(&format!("{l}.mlp.gate_proj"), mlp, w)?;
            self.matrix(&format!("{l}.mlp.up_proj"), mlp, w)?;
            self.matrix(&format!("{l}.mlp.down_proj"), w, mlp)?;
        }
        norm(self, format!("{prefix}.norm"))
    }
}

pub(super) fn write_json(path: &Path, v: &serde_json::Value) -> Result<()> {
    let text = serde_json::to_string_pretty(v).map_err(|e| ModelError::Checkpoint {
        path: path.to_path_buf(),
        msg: e.to_string(),
    })?;
    std::fs::write(path, text).map_err(|source| ModelError::Io {
        path: path.to_path_buf(),
        source,
    })
}

pub(super) fn save(map: &HashMap<String, Tensor>, path: &Path) -> Result<()> {
    candle_core::safetensors::save(map, path).map_err(|e| ModelError::Checkpoint {
        path: path.to_path_buf(),
        msg: format!("cannot write: {e}"),
    })
}

/// The word-level tokenizer the tiny checkpoints use (the shared fixtures' vocabulary,
/// plus a few more task words): lower-case words, punctuation and the numbers 0..=255.
pub fn tokenizer_json() -> serde_json::Value {
    let mut vocab = serde_json::Map::new();
    let words = [
        "<pad>", "<eos>", "<bos>", "<unk>", "pick", "up", "the", "red", "cube", "and", "place",
        "it", "in", "box", "task", "state", "action", ":", ",", ";",
    ];
    let mut id = 0u32;
    let mut add = |w: &str, vocab: &mut serde_json::Map<String, serde_json::Value>| {
        vocab.insert(w.to_string(), json!(id));
        id += 1;
    };
    for w in words {
        add(w, &mut vocab);
    }
    for n in 0..=255 {
        add(&n.to_string(), &mut vocab);
    }
    for w in [
        "green", "blue", "yellow", "put", "move", "push", "open", "close", "drawer", "on", "to",
        "of", "a", "left", "right", "top", "bottom", "table", "bowl", "plate", "mug", "pot",
        "stove", "-", ".",
    ] {
        add(w, &mut vocab);
    }
    json!({
        "version": "1.0",
        "truncation": null,
        "padding": null,
        "added_tokens": [],
        "normalizer": null,
        "pre_tokenizer": {"type": "Whitespace"},
        "post_processor": null,
        "decoder": null,
        "model": {"type": "WordLevel", "vocab": vocab, "unk_token": "<unk>"}
    })
}

/// `input_features`: the state and the cameras (written sorted by key).
pub(super) fn features_json(f: &Features) -> serde_json::Value {
    let mut m = serde_json::Map::new();
    m.insert(
        "observation.state".into(),
        json!({"type": "STATE", "shape": [f.state_dim]}),
    );
    for c in &f.cameras {
        m.insert(
            format!("observation.images.{c}"),
            json!({"type": "VISUAL", "shape": [3, f.image, f.image]}),
        );
    }
    serde_json::Value::Object(m)
}

/// `output_features`.
pub(super) fn action_json(f: &Features) -> serde_json::Value {
    json!({"action": {"type": "ACTION", "shape": [f.action_dim]}})
}

/// The postprocessor's state file (LeRobot's name for step 0's stats).
pub(super) const POST_FILE: &str = "policy_postprocessor_step_0_unnormalizer_processor.safetensors";

/// Draws the state and action stats (MEAN_STD: mean 0.5·N, std 0.5 + min(|mean|, 1);
/// QUANTILES: q01 0.5·N, q99 above it), writes them to `pre_file` and [`POST_FILE`], and
/// returns the `norm_map` (images IDENTITY).
pub(super) fn write_stats(
    g: &mut Gen,
    out: &Path,
    f: &Features,
    quantiles: bool,
    pre_file: &str,
) -> Result<serde_json::Value> {
    let (mode, lo, hi) = if quantiles {
        ("QUANTILES", "q01", "q99")
    } else {
        ("MEAN_STD", "mean", "std")
    };
    let mut stats = HashMap::new();
    for (feat, dim) in [("observation.state", f.state_dim), ("action", f.action_dim)] {
        let a: Vec<f32> = g.normal(dim, 0.5);
        let b: Vec<f32> = if quantiles {
            a.iter().map(|x| x + 2.0 + (x.abs() % 1.0)).collect()
        } else {
            a.iter().map(|x| 0.5 + x.abs().min(1.0)).collect()
        };
        stats.insert(
            format!("{feat}.{lo}"),
            Tensor::from_vec(a, dim, &Device::Cpu)?,
        );
        stats.insert(
            format!("{feat}.{hi}"),
            Tensor::from_vec(b, dim, &Device::Cpu)?,
        );
    }
    save(&stats, &out.join(pre_file))?;
    save(&stats, &out.join(POST_FILE))?;
    Ok(json!({"VISUAL": "IDENTITY", "STATE": mode, "ACTION": mode}))
}

/// The preprocessor's `normalizer_processor` step (every feature, the stats in `pre_file`).
pub(super) fn normalizer_step(
    f: &Features,
    norm_map: &serde_json::Value,
    pre_file: &str,
) -> serde_json::Value {
    let mut all_features = features_json(f);
    all_features["action"] = action_json(f)["action"].clone();
    json!({"registry_name": "normalizer_processor",
        "config": {"eps": 1e-8, "features": all_features, "norm_map": norm_map},
        "state_file": pre_file})
}

/// The preprocessor's `tokenizer_processor` step.
pub(super) fn tokenizer_step(max_len: usize, tokenizer_name: &str) -> serde_json::Value {
    json!({"registry_name": "tokenizer_processor", "config": {
        "max_length": max_len, "task_key": "task", "padding_side": "right",
        "padding": "max_length", "truncation": true, "tokenizer_name": tokenizer_name}})
}

pub(super) fn device_step() -> serde_json::Value {
    json!({"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": null}})
}

/// `policy_postprocessor.json`: unnormalize the actions, then the device step.
pub(super) fn write_postprocessor(
    out: &Path,
    f: &Features,
    norm_map: &serde_json::Value,
) -> Result<()> {
    write_json(
        &out.join("policy_postprocessor.json"),
        &json!({"name": "policy_postprocessor", "steps": [
            {"registry_name": "unnormalizer_processor", "config": {"eps": 1e-8,
                "features": action_json(f), "norm_map": norm_map},
             "state_file": POST_FILE},
            device_step()]}),
    )
}

pub(super) fn create_dir(out: &Path) -> Result<()> {
    std::fs::create_dir_all(out).map_err(|source| ModelError::Io {
        path: out.to_path_buf(),
        source,
    })
}
