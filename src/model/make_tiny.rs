//! `make-tiny`: writes a random checkpoint in the full LeRobot layout (config.json,
//! model.safetensors, pre/post processor JSON + normalizer safetensors, tokenizer.json and
//! the `vla_attc.json` sidecar) that [`crate::model::Policy::load`] reads back: PI0 / PI0.5
//! here, SmolVLA in [`smolvla`].
//!
//! Weights are drawn like the shared fixtures: matrices N(0, 1/fan_in), vectors
//! 0.1·N(0, 1), from a ChaCha8 stream seeded by `--seed`, so a seed always gives the same
//! checkpoint.

mod smolvla;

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
const MAX_DIM: usize = 32;
const PATCH: usize = 14;
const IMAGE: usize = 224;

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

    /// A norm scale `1 + 0.1·N(0, 1)` (LayerNorm, Llama's RMSNorm).
    fn scale(&mut self, key: &str, n: usize) -> Result<()> {
        let w: Vec<f32> = self.normal(n, 0.1).iter().map(|x| 1.0 + x).collect();
        self.put(key, &[n], w)
    }

    /// A LayerNorm: scale `1 + 0.1·N`, bias `0.1·N`.
    fn layer_norm(&mut self, key: &str, n: usize) -> Result<()> {
        self.scale(&format!("{key}.weight"), n)?;
        self.vector(&format!("{key}.bias"), n)
    }

    /// Every tensor to bf16 (the full presets: halves the file; the loader converts per
    /// --dtype).
    fn store_bf16(&mut self) -> Result<()> {
        for t in self.map.values_mut() {
            *t = t.to_dtype(candle_core::DType::BF16)?;
        }
        Ok(())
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

/// `input_features`: the state and the cameras (written sorted by key).
fn features_json(f: &Features) -> serde_json::Value {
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
fn action_json(f: &Features) -> serde_json::Value {
    json!({"action": {"type": "ACTION", "shape": [f.action_dim]}})
}

/// The postprocessor's state file (LeRobot's name for step 0's stats).
const POST_FILE: &str = "policy_postprocessor_step_0_unnormalizer_processor.safetensors";

/// Draws the state and action stats (MEAN_STD: mean 0.5·N, std 0.5 + min(|mean|, 1);
/// QUANTILES: q01 0.5·N, q99 above it), writes them to `pre_file` and [`POST_FILE`], and
/// returns the `norm_map` (images IDENTITY).
fn write_stats(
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
fn normalizer_step(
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
fn tokenizer_step(max_len: usize, tokenizer_name: &str) -> serde_json::Value {
    json!({"registry_name": "tokenizer_processor", "config": {
        "max_length": max_len, "task_key": "task", "padding_side": "right",
        "padding": "max_length", "truncation": true, "tokenizer_name": tokenizer_name}})
}

fn device_step() -> serde_json::Value {
    json!({"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": null}})
}

/// `policy_postprocessor.json`: unnormalize the actions, then the device step.
fn write_postprocessor(out: &Path, f: &Features, norm_map: &serde_json::Value) -> Result<()> {
    write_json(
        &out.join("policy_postprocessor.json"),
        &json!({"name": "policy_postprocessor", "steps": [
            {"registry_name": "unnormalizer_processor", "config": {"eps": 1e-8,
                "features": action_json(f), "norm_map": norm_map},
             "state_file": POST_FILE},
            device_step()]}),
    )
}

fn create_dir(out: &Path) -> Result<()> {
    std::fs::create_dir_all(out).map_err(|source| ModelError::Io {
        path: out.to_path_buf(),
        source,
    })
}

/// Writes a random checkpoint directory with the family's default features
/// ([`Features::default_for`]).
pub fn write_checkpoint(opts: &MakeTinyOptions) -> Result<()> {
    write_checkpoint_with(opts, &Features::default_for(opts.kind))
}

/// Writes a random checkpoint directory whose image features are `cameras` (the other
/// features the family's defaults: PI state 8, actions 7; [`LIBERO_CAMERAS`] gives
/// LIBERO-shaped features for PI, [`Features::libero`] for any family).
pub fn write_checkpoint_with_cameras(opts: &MakeTinyOptions, cameras: &[&str]) -> Result<()> {
    write_checkpoint_with(
        opts,
        &Features {
            cameras: cameras.iter().map(|c| c.to_string()).collect(),
            ..Features::default_for(opts.kind)
        },
    )
}

/// Writes a random checkpoint directory declaring `features`.
pub fn write_checkpoint_with(opts: &MakeTinyOptions, features: &Features) -> Result<()> {
    if features.cameras.is_empty() {
        return Err(ModelError::invalid(
            "cameras",
            "a checkpoint needs at least one camera",
        ));
    }
    create_dir(&opts.out)?;
    match opts.kind {
        PolicyKind::Pi0 | PolicyKind::Pi05 => write_pi(opts, features),
        PolicyKind::SmolVla => smolvla::write(opts, features),
    }
}

/// PI0 / PI0.5.
fn write_pi(opts: &MakeTinyOptions, features: &Features) -> Result<()> {
    let out = &opts.out;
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
            g.layer_norm(&format!("{l}.{n}"), vw)?;
        }
        for p in ["q_proj", "k_proj", "v_proj", "out_proj"] {
            g.linear(&format!("{l}.self_attn.{p}"), vw, vw)?;
        }
        g.linear(&format!("{l}.mlp.fc1"), vmlp, vw)?;
        g.linear(&format!("{l}.mlp.fc2"), vw, vmlp)?;
    }
    g.layer_norm(&format!("{vis}.post_layernorm"), vw)?;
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
        g.store_bf16()?;
    }
    save(&g.map, &out.join("model.safetensors"))?;

    // Normalization stats, as LeRobot's processors store them.
    let pre_file = if pi05 {
        "policy_preprocessor_step_3_normalizer_processor.safetensors"
    } else {
        "policy_preprocessor_step_6_normalizer_processor.safetensors"
    };
    let norm_map = write_stats(&mut g, out, features, pi05, pre_file)?;
    let normalizer = normalizer_step(features, &norm_map, pre_file);
    let tokenizer_step = tokenizer_step(d.max_len, "google/paligemma-3b-pt-224");
    let steps = if pi05 {
        vec![
            json!({"registry_name": "rename_observations_processor", "config": {"rename_map": {}}}),
            json!({"registry_name": "to_batch_processor", "config": {}}),
            normalizer,
            json!({"registry_name": "pi05_prepare_state_tokenizer_processor_step", "config": {}}),
            tokenizer_step,
            device_step(),
        ]
    } else {
        vec![
            json!({"registry_name": "rename_observations_processor", "config": {"rename_map": {}}}),
            json!({"registry_name": "to_batch_processor", "config": {}}),
            json!({"registry_name": "pi0_new_line_processor", "config": {}}),
            tokenizer_step,
            device_step(),
            normalizer,
        ]
    };
    write_json(
        &out.join("policy_preprocessor.json"),
        &json!({"name": "policy_preprocessor", "steps": steps}),
    )?;
    write_postprocessor(out, features, &norm_map)?;
    write_json(
        &out.join("config.json"),
        &json!({
            "type": opts.kind.as_str(),
            "n_obs_steps": 1,
            "input_features": features_json(features),
            "output_features": action_json(features),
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
