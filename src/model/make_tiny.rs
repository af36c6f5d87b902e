//! `make-tiny`: writes a random checkpoint in the full LeRobot layout (config.json,
//! model.safetensors, pre/post processor JSON + normalizer safetensors, tokenizer.json and
//! the `vla_attc.json` sidecar) that [`crate::model::Policy::load`] reads back.
//!
//! Weights are drawn like the shared fixtures: matrices N(0, 1/fan_in), vectors
//! 0.1·N(0, 1), from a ChaCha8 stream seeded by `--seed`, so a seed always gives the same
//! checkpoint.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde_json::json;

use super::{ModelError, PolicyKind, Result};

/// Size presets.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Preset {
    /// The fixture-sized `dummy` Gemma (64 wide, 4 deep) with a 32-wide SigLIP.
    Tiny,
    /// PI0 proportions at 1/4 width and 1/3 depth (`docs/MODEL.md#bench-preset`): the performance yardstick.
    Bench,
    /// The real PI0 shapes (SigLIP So400m, Gemma 2B VLM, Gemma 300M expert, the full
    /// 257152-token vocabulary; about 3.5B parameters) with random weights, stored as
    /// bf16 (7 GB): for GPU timing, not for this repository's tests.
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

struct Dims {
    vis: (usize, usize, usize, usize), // width, depth, mlp, heads
    vlm: (usize, usize, usize, usize), // width, depth, mlp, head_dim
    exp: (usize, usize, usize, usize),
    heads: usize,
    vocab: usize,
    variant: &'static str,
    max_len: usize,
}

fn dims(preset: Preset, kind: PolicyKind) -> Dims {
    let max_len = match (preset, kind) {
        (_, PolicyKind::Pi05) => 200,
        (_, PolicyKind::Pi0 | PolicyKind::SmolVla) => 48,
    };
    match preset {
        Preset::Tiny => Dims {
            vis: (32, 2, 64, 2),
            vlm: (64, 4, 128, 16),
            exp: (64, 4, 128, 16),
            heads: 8,
            vocab: 1024,
            variant: "dummy",
            max_len,
        },
        Preset::Bench => Dims {
            vis: (288, 9, 1076, 4),
            vlm: (512, 6, 4096, 64),
            exp: (256, 6, 1024, 64),
            heads: 8,
            vocab: 1024,
            variant: "bench",
            max_len,
        },
        Preset::Full => Dims {
            vis: (1152, 27, 4304, 16),
            vlm: (2048, 18, 16384, 256),
            exp: (1024, 18, 4096, 256),
            heads: 8,
            vocab: 257_152,
            variant: "gemma_2b",
            max_len,
        },
    }
}

pub const STATE_DIM: usize = 8;
pub const ACTION_DIM: usize = 7;
pub const CAMERAS: [&str; 2] = ["base_0_rgb", "left_wrist_0_rgb"];
/// The cameras of LeRobot's LIBERO environment (`agentview_image` -> `image`,
/// `robot0_eye_in_hand_image` -> `image2`), as a `pi0_libero`-style checkpoint declares them.
pub const LIBERO_CAMERAS: [&str; 2] = ["image", "image2"];
const MAX_DIM: usize = 32;
const PATCH: usize = 14;
const IMAGE: usize = 224;

struct Gen {
    rng: ChaCha8Rng,
    map: HashMap<String, Tensor>,
}

impl Gen {
    fn normal(&mut self, n: usize, std: f32) -> Vec<f32> {
        (0..n)
            .map(|_| {
                let z: f32 = StandardNormal.sample(&mut self.rng);
                z * std
            })
            .collect()
    }

    fn put(&mut self, key: &str, shape: &[usize], data: Vec<f32>) -> Result<()> {
        let t = Tensor::from_vec(data, shape, &Device::Cpu)?;
        self.map.insert(format!("model.{key}"), t);
        Ok(())
    }

    /// A `[out, in]` matrix N(0, 1/in).
    fn matrix(&mut self, key: &str, out: usize, input: usize) -> Result<()> {
        let v = self.normal(out * input, 1.0 / (input as f32).sqrt());
        self.put(&format!("{key}.weight"), &[out, input], v)
    }

    fn vector(&mut self, key: &str, n: usize) -> Result<()> {
        let v = self.normal(n, 0.1);
        self.put(key, &[n], v)
    }

    fn linear(&mut self, key: &str, out: usize, input: usize) -> Result<()> {
        self.matrix(key, out, input)?;
        self.vector(&format!("{key}.bias"), out)
    }

    fn gemma(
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

fn write_json(path: &Path, v: &serde_json::Value) -> Result<()> {
    let text = serde_json::to_string_pretty(v).map_err(|e| ModelError::Checkpoint {
        path: path.to_path_buf(),
        msg: e.to_string(),
    })?;
    std::fs::write(path, text).map_err(|source| ModelError::Io {
        path: path.to_path_buf(),
        source,
    })
}

fn save(map: &HashMap<String, Tensor>, path: &Path) -> Result<()> {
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

fn features_json(cameras: &[&str]) -> serde_json::Value {
    let mut f = serde_json::Map::new();
    f.insert(
        "observation.state".into(),
        json!({"type": "STATE", "shape": [STATE_DIM]}),
    );
    for c in cameras {
        f.insert(
            format!("observation.images.{c}"),
            json!({"type": "VISUAL", "shape": [3, IMAGE, IMAGE]}),
        );
    }
    serde_json::Value::Object(f)
}

/// Writes a random checkpoint directory with the cameras [`CAMERAS`].
pub fn write_checkpoint(opts: &MakeTinyOptions) -> Result<()> {
    write_checkpoint_with_cameras(opts, &CAMERAS)
}

/// Writes a random checkpoint directory whose image features are `cameras` (state 8,
/// actions 7, as [`CAMERAS`]; [`LIBERO_CAMERAS`] gives LIBERO-shaped features).
pub fn write_checkpoint_with_cameras(opts: &MakeTinyOptions, cameras: &[&str]) -> Result<()> {
    if opts.kind == PolicyKind::SmolVla {
        return Err(ModelError::invalid(
            "kind",
            "make-tiny writes PI0 / PI0.5 checkpoints; for SmolVLA use LeRobot's generator (shared/tools/make_tiny_smolvla.py)",
        ));
    }
    let out = &opts.out;
    std::fs::create_dir_all(out).map_err(|source| ModelError::Io {
        path: out.clone(),
        source,
    })?;
    let d = dims(opts.preset, opts.kind);
    let pi05 = opts.kind == PolicyKind::Pi05;
    let mut g = Gen {
        rng: ChaCha8Rng::seed_from_u64(opts.seed),
        map: HashMap::new(),
    };
    let vis = "paligemma_with_expert.paligemma.model.vision_tower.vision_model";
    let (vw, vdepth, vmlp, vheads) = d.vis;
    let n_patches = (IMAGE / PATCH) * (IMAGE / PATCH);
    let conv = g.normal(
        vw * 3 * PATCH * PATCH,
        1.0 / ((3 * PATCH * PATCH) as f32).sqrt(),
    );
    g.put(
        &format!("{vis}.embeddings.patch_embedding.weight"),
        &[vw, 3, PATCH, PATCH],
        conv,
    )?;
    g.vector(&format!("{vis}.embeddings.patch_embedding.bias"), vw)?;
    let pos = g.normal(n_patches * vw, 0.1);
    g.put(
        &format!("{vis}.embeddings.position_embedding.weight"),
        &[n_patches, vw],
        pos,
    )?;
    for i in 0..vdepth {
        let l = format!("{vis}.encoder.layers.{i}");
        for n in ["layer_norm1", "layer_norm2"] {
            let w: Vec<f32> = g.normal(vw, 0.1).iter().map(|x| 1.0 + x).collect();
            g.put(&format!("{l}.{n}.weight"), &[vw], w)?;
            g.vector(&format!("{l}.{n}.bias"), vw)?;
        }
        for p in ["q_proj", "k_proj", "v_proj", "out_proj"] {
            g.linear(&format!("{l}.self_attn.{p}"), vw, vw)?;
        }
        g.linear(&format!("{l}.mlp.fc1"), vmlp, vw)?;
        g.linear(&format!("{l}.mlp.fc2"), vw, vmlp)?;
    }
    let w: Vec<f32> = g.normal(vw, 0.1).iter().map(|x| 1.0 + x).collect();
    g.put(&format!("{vis}.post_layernorm.weight"), &[vw], w)?;
    g.vector(&format!("{vis}.post_layernorm.bias"), vw)?;
    let (lw, ew) = (d.vlm.0, d.exp.0);
    g.linear(
        "paligemma_with_expert.paligemma.model.multi_modal_projector.linear",
        lw,
        vw,
    )?;
    let emb = g.normal(d.vocab * lw, 1.0 / (lw as f32).sqrt());
    g.put(
        "paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight",
        &[d.vocab, lw],
        emb,
    )?;
    g.matrix("paligemma_with_expert.paligemma.lm_head", d.vocab, lw)?;
    g.gemma(
        "paligemma_with_expert.paligemma.model.language_model",
        d.vlm,
        d.heads,
        false,
    )?;
    g.gemma(
        "paligemma_with_expert.gemma_expert.model",
        d.exp,
        d.heads,
        pi05,
    )?;
    g.matrix("paligemma_with_expert.gemma_expert.lm_head", d.vocab, ew)?;
    g.linear("action_in_proj", ew, MAX_DIM)?;
    g.linear("action_out_proj", MAX_DIM, ew)?;
    if pi05 {
        g.linear("time_mlp_in", ew, ew)?;
        g.linear("time_mlp_out", ew, ew)?;
    } else {
        g.linear("state_proj", ew, MAX_DIM)?;
        g.linear("action_time_mlp_in", ew, 2 * ew)?;
        g.linear("action_time_mlp_out", ew, ew)?;
    }
    if opts.preset == Preset::Full {
        // Halves the file (7 GB); the loader converts per --dtype.
        for t in g.map.values_mut() {
            *t = t.to_dtype(candle_core::DType::BF16)?;
        }
    }
    save(&g.map, &out.join("model.safetensors"))?;

    // Normalization stats, as LeRobot's processors store them.
    let (mode, lo, hi) = if pi05 {
        ("QUANTILES", "q01", "q99")
    } else {
        ("MEAN_STD", "mean", "std")
    };
    let mut stats = HashMap::new();
    for (feat, dim) in [("observation.state", STATE_DIM), ("action", ACTION_DIM)] {
        let a: Vec<f32> = g.normal(dim, 0.5);
        let b: Vec<f32> = if pi05 {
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
    let pre_file = if pi05 {
        "policy_preprocessor_step_3_normalizer_processor.safetensors"
    } else {
        "policy_preprocessor_step_6_normalizer_processor.safetensors"
    };
    let post_file = "policy_postprocessor_step_0_unnormalizer_processor.safetensors";
    save(&stats, &out.join(pre_file))?;
    save(&stats, &out.join(post_file))?;
    let norm_map = json!({"VISUAL": "IDENTITY", "STATE": mode, "ACTION": mode});
    let mut all_features = features_json(cameras);
    all_features["action"] = json!({"type": "ACTION", "shape": [ACTION_DIM]});
    let normalizer = json!({"registry_name": "normalizer_processor",
        "config": {"eps": 1e-8, "features": all_features, "norm_map": norm_map},
        "state_file": pre_file});
    let tokenizer_step = json!({"registry_name": "tokenizer_processor", "config": {
        "max_length": d.max_len, "task_key": "task", "padding_side": "right",
        "padding": "max_length", "truncation": true, "tokenizer_name": "google/paligemma-3b-pt-224"}});
    let steps = if pi05 {
        vec![
            json!({"registry_name": "rename_observations_processor", "config": {"rename_map": {}}}),
            json!({"registry_name": "to_batch_processor", "config": {}}),
            normalizer,
            json!({"registry_name": "pi05_prepare_state_tokenizer_processor_step", "config": {}}),
            tokenizer_step,
            json!({"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": null}}),
        ]
    } else {
        vec![
            json!({"registry_name": "rename_observations_processor", "config": {"rename_map": {}}}),
            json!({"registry_name": "to_batch_processor", "config": {}}),
            json!({"registry_name": "pi0_new_line_processor", "config": {}}),
            tokenizer_step,
            json!({"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": null}}),
            normalizer,
        ]
    };
    write_json(
        &out.join("policy_preprocessor.json"),
        &json!({"name": "policy_preprocessor", "steps": steps}),
    )?;
    write_json(
        &out.join("policy_postprocessor.json"),
        &json!({"name": "policy_postprocessor", "steps": [
            {"registry_name": "unnormalizer_processor", "config": {"eps": 1e-8,
                "features": {"action": {"type": "ACTION", "shape": [ACTION_DIM]}}, "norm_map": norm_map},
             "state_file": post_file},
            {"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": null}}]}),
    )?;
    write_json(
        &out.join("config.json"),
        &json!({
            "type": opts.kind.as_str(),
            "n_obs_steps": 1,
            "input_features": features_json(cameras),
            "output_features": {"action": {"type": "ACTION", "shape": [ACTION_DIM]}},
            "device": "cpu",
            "paligemma_variant": d.variant,
            "action_expert_variant": if d.variant == "gemma_2b" { "gemma_300m" } else { d.variant },
            "dtype": "float32",
            "chunk_size": 50,
            "n_action_steps": 50,
            "max_state_dim": MAX_DIM,
            "max_action_dim": MAX_DIM,
            "num_inference_steps": 10,
            "min_period": 0.004,
            "max_period": 4.0,
            "image_resolution": [IMAGE, IMAGE],
            "empty_cameras": 0,
            "normalization_mapping": norm_map,
            "tokenizer_max_length": d.max_len,
        }),
    )?;
    write_json(
        &out.join("vla_attc.json"),
        &json!({"vision": {"num_attention_heads": vheads},
                "vlm": {"num_heads": d.heads, "num_kv_heads": 1},
                "expert": {"num_heads": d.heads, "num_kv_heads": 1}}),
    )?;
    write_json(&out.join("tokenizer.json"), &tokenizer_json())?;
    Ok(())
}
