//! `make-tiny --kind smolvla`: a random SmolVLA checkpoint in the layout LeRobot 0.6.1's
//! `SmolVLAPolicy.save_pretrained` writes (the `tiny_smolvla` fixture's): the SmolVLM
//! vision tower and connector, its text model truncated to `num_vlm_layers`, the action
//! expert (width `int(0.75 * text width)`, `attention_mode` `cross_attn`, a self-attention
//! layer every 2), `state_proj` / `action_*` heads, MEAN_STD stats with the normalizer as
//! the last preprocessor step, a byte-level BPE `tokenizer.json` and (tiny, bench) the
//! `vla_attc.json` sidecar with the head counts and eps. What the loader reads of it is in
//! `src/model/smolvla.rs`.

use std::collections::HashMap;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::json;

use super::common::{
    action_json, device_step, features_json, normalizer_step, save, tokenizer_step, write_json,
    write_postprocessor, write_stats, Features, Gen, MakeTinyOptions, Preset, MAX_DIM,
};
use crate::model::Result;

const VISION: &str = "vlm_with_expert.vlm.model.vision_model";
const CONNECTOR: &str = "vlm_with_expert.vlm.model.connector.modality_projection.proj";
const TEXT: &str = "vlm_with_expert.vlm.model.text_model";
const EXPERT: &str = "vlm_with_expert.lm_expert";
/// The backbone every preset names (its tokenizer's name too). The full preset has its
/// shapes, so the loader's table of known backbones gives the head counts; tiny and bench
/// write them in the sidecar, which the loader reads first.
const VLM_NAME: &str = "HuggingFaceTB/SmolVLM2-500M-Video-Instruct";
const PATCH: usize = 16;
const SCALE_FACTOR: usize = 4;
const TOKENIZER_MAX_LENGTH: usize = 48;
const SELF_ATTN_EVERY_N_LAYERS: usize = 2;
const VISION_LAYER_NORM_EPS: f64 = 1e-6;
const RMS_NORM_EPS: f64 = 1e-5;
/// Normalizer file: the 6th preprocessor step (index 5), as LeRobot names it.
const PRE_FILE: &str = "policy_preprocessor_step_5_normalizer_processor.safetensors";

/// A SmolVLA preset's dims.
struct Dims {
    vision_width: usize,
    vision_depth: usize,
    vision_mlp: usize,
    vision_heads: usize,
    /// The vision tower's input side (`resize_imgs_with_padding`).
    image: usize,
    text_width: usize,
    text_depth: usize,
    text_mlp: usize,
    heads: usize,
    kv_heads: usize,
    head_dim: usize,
    vocab: usize,
    /// Whether `vla_attc.json` gives the head counts (else the table of known backbones).
    sidecar: bool,
}

fn dims(preset: Preset) -> Dims {
    match preset {
        // The `tiny_smolvla` fixture's dims.
        Preset::Tiny => Dims {
            vision_width: 32,
            vision_depth: 2,
            vision_mlp: 64,
            vision_heads: 2,
            image: 128,
            text_width: 64,
            text_depth: 4,
            text_mlp: 128,
            heads: 4,
            kv_heads: 2,
            head_dim: 16,
            vocab: 512,
            sidecar: true,
        },
        // smolvla_base's proportions at half width and half depth, head counts kept (text
        // head dim 32 instead of 64, as 480 = 15 x 32), at 256 px (16 image tokens per
        // camera instead of 64): with its 3 cameras about 20 GFLOP of prefill (SigLIP's 768
        // tokens 18, the text model's ~55 tokens 2), which on 2 cores is about 0.2 s (PI0's
        // bench: 0.38 s in the same run) and 10 Euler steps about 0.25 s, so `bench` stays a
        // CPU yardstick (full: ~10 s a prefill). Vocabulary 1024, as PI's bench.
        Preset::Bench => Dims {
            vision_width: 384,
            vision_depth: 6,
            vision_mlp: 1536,
            vision_heads: 6,
            image: 256,
            text_width: 480,
            text_depth: 8,
            text_mlp: 1280,
            heads: 15,
            kv_heads: 5,
            head_dim: 32,
            vocab: 1024,
            sidecar: true,
        },
        // lerobot/smolvla_base: SmolVLM2-500M's SigLIP (768 x 12, 512 px) and its text
        // model (960 wide, 15 heads / 5 KV heads of 64) truncated to 16 layers.
        Preset::Full => Dims {
            vision_width: 768,
            vision_depth: 12,
            vision_mlp: 3072,
            vision_heads: 12,
            image: 512,
            text_width: 960,
            text_depth: 16,
            text_mlp: 2560,
            heads: 15,
            kv_heads: 5,
            head_dim: 64,
            vocab: 49_280,
            sidecar: false,
        },
    }
}

/// LeRobot's `get_intermediate_size` (smolvlm_with_expert.py): the expert's MLP size.
fn intermediate_size(width: usize) -> usize {
    let (multiplier, multiple_of) = (4, 256);
    let h = multiplier * (2 * width / 3);
    multiple_of * h.div_ceil(multiple_of)
}

/// LeRobot's `int(hidden_size * expert_width_multiplier)` at 0.75.
fn expert_width(text_width: usize) -> usize {
    text_width * 3 / 4
}

impl Gen {
    /// A Llama decoder layer's attention and MLP (no biases) with RMSNorm scales
    /// `1 + 0.1·N`; `kv_in` is the input width of k/v_proj.
    #[allow(clippy::too_many_arguments)]
    fn llama_layer(
        &mut self,
        l: &str,
        width: usize,
        mlp: usize,
        q_rows: usize,
        kv_rows: usize,
        kv_in: usize,
    ) -> Result<()> {
        self.scale(&format!("{l}.input_layernorm.weight"), width)?;
        self.matrix(&format!("{l}.self_attn.q_proj"), q_rows, width)?;
        self.matrix(&format!("{l}.self_attn.k_proj"), kv_rows, kv_in)?;
        self.matrix(&format!("{l}.self_attn.v_proj"), kv_rows, kv_in)?;
        self.matrix(&format!("{l}.self_attn.o_proj"), width, q_rows)?;
        self.scale(&format!("{l}.post_attention_layernorm.weight"), width)?;
        self.matrix(&format!("{l}.mlp.gate_proj"), mlp, width)?;
        self.matrix(&format!("{l}.mlp.up_proj"), mlp, width)?;
        self.matrix(&format!("{l}.mlp.down_proj"), width, mlp)
    }
}

/// Writes the checkpoint (the directory exists).
pub(super) fn write(opts: &MakeTinyOptions, features: &Features) -> Result<()> {
    let out = &opts.out;
    let d = dims(opts.preset);
    let mut g = Gen {
        rng: ChaCha8Rng::seed_from_u64(opts.seed),
        map: HashMap::new(),
    };

    // Vision tower (SigLIP, as SmolVLM names it).
    let vw = d.vision_width;
    let n_patches = (d.image / PATCH) * (d.image / PATCH);
    let conv = g.normal(
        vw * 3 * PATCH * PATCH,
        1.0 / ((3 * PATCH * PATCH) as f32).sqrt(),
    );
    g.put(
        &format!("{VISION}.embeddings.patch_embedding.weight"),
        &[vw, 3, PATCH, PATCH],
        conv,
    )?;
    g.vector(&format!("{VISION}.embeddings.patch_embedding.bias"), vw)?;
    let pos = g.normal(n_patches * vw, 0.1);
    g.put(
        &format!("{VISION}.embeddings.position_embedding.weight"),
        &[n_patches, vw],
        pos,
    )?;
    for i in 0..d.vision_depth {
        let l = format!("{VISION}.encoder.layers.{i}");
        g.layer_norm(&format!("{l}.layer_norm1"), vw)?;
        for p in ["q_proj", "k_proj", "v_proj", "out_proj"] {
            g.linear(&format!("{l}.self_attn.{p}"), vw, vw)?;
        }
        g.layer_norm(&format!("{l}.layer_norm2"), vw)?;
        g.linear(&format!("{l}.mlp.fc1"), d.vision_mlp, vw)?;
        g.linear(&format!("{l}.mlp.fc2"), vw, d.vision_mlp)?;
    }
    g.layer_norm(&format!("{VISION}.post_layernorm"), vw)?;

    // Connector: pixel shuffle by 4, then Linear(16 * vision width -> text width), no bias.
    let tw = d.text_width;
    g.matrix(CONNECTOR, tw, vw * SCALE_FACTOR * SCALE_FACTOR)?;

    // Text model, truncated to `num_vlm_layers` (= its depth here), and the unused lm_head
    // LeRobot keeps.
    let emb = g.normal(d.vocab * tw, 1.0 / (tw as f32).sqrt());
    g.put(&format!("{TEXT}.embed_tokens.weight"), &[d.vocab, tw], emb)?;
    let (q_rows, kv_rows) = (d.heads * d.head_dim, d.kv_heads * d.head_dim);
    for i in 0..d.text_depth {
        g.llama_layer(
            &format!("{TEXT}.layers.{i}"),
            tw,
            d.text_mlp,
            q_rows,
            kv_rows,
            tw,
        )?;
    }
    g.scale(&format!("{TEXT}.norm.weight"), tw)?;
    g.matrix("vlm_with_expert.vlm.lm_head", d.vocab, tw)?;

    // Action expert: one layer per VLM layer (num_expert_layers -1); cross_attn with a
    // self-attention layer every 2, so even layers read [prefix; actions] through their
    // own k/v (ew -> kv), odd ones the VLM's K/V (kv -> kv).
    let ew = expert_width(tw);
    let e_mlp = intermediate_size(ew);
    for j in 0..d.text_depth {
        let kv_in = if j % SELF_ATTN_EVERY_N_LAYERS == 0 {
            ew
        } else {
            kv_rows
        };
        g.llama_layer(
            &format!("{EXPERT}.layers.{j}"),
            ew,
            e_mlp,
            q_rows,
            kv_rows,
            kv_in,
        )?;
    }
    g.scale(&format!("{EXPERT}.norm.weight"), ew)?;

    // The flow-matching heads.
    g.linear("state_proj", tw, MAX_DIM)?;
    g.linear("action_in_proj", ew, MAX_DIM)?;
    g.linear("action_out_proj", MAX_DIM, ew)?;
    g.linear("action_time_mlp_in", ew, 2 * ew)?;
    g.linear("action_time_mlp_out", ew, ew)?;
    if opts.preset == Preset::Full {
        // As smolvla_base stores it (0.9 GB); the loader converts per --dtype.
        g.store_bf16()?;
    }
    save(&g.map, &out.join("model.safetensors"))?;

    // Processors: MEAN_STD, the normalizer last (after the device step), as LeRobot's
    // `make_smolvla_pre_post_processors`.
    let norm_map = write_stats(&mut g, out, features, false, PRE_FILE)?;
    write_json(
        &out.join("policy_preprocessor.json"),
        &json!({"name": "policy_preprocessor", "steps": [
            {"registry_name": "rename_observations_processor", "config": {"rename_map": {}}},
            {"registry_name": "to_batch_processor", "config": {}},
            {"registry_name": "smolvla_new_line_processor", "config": {}},
            tokenizer_step(TOKENIZER_MAX_LENGTH, VLM_NAME),
            device_step(),
            normalizer_step(features, &norm_map, PRE_FILE),
        ]}),
    )?;
    write_postprocessor(out, features, &norm_map)?;
    write_json(
        &out.join("config.json"),
        &config_json(opts.preset, &d, features, &norm_map),
    )?;
    if d.sidecar {
        write_json(
            &out.join("vla_attc.json"),
            &json!({
                "vision": {"num_attention_heads": d.vision_heads, "image_size": d.image,
                    "patch_size": PATCH, "layer_norm_eps": VISION_LAYER_NORM_EPS,
                    "scale_factor": SCALE_FACTOR},
                "vlm": {"num_heads": d.heads, "num_kv_heads": d.kv_heads,
                    "head_dim": d.head_dim, "rms_norm_eps": RMS_NORM_EPS, "rope_theta": 10000.0},
                "expert": {"num_heads": d.heads, "num_kv_heads": d.kv_heads,
                    "head_dim": d.head_dim, "rms_norm_eps": RMS_NORM_EPS},
            }),
        )?;
    }
    write_json(&out.join("tokenizer.json"), &tokenizer_json(d.vocab))?;
    Ok(())
}

/// `config.json`: every field of LeRobot 0.6.1's `SmolVLAConfig` (as the fixture's; keys
/// sorted), with its defaults where the preset does not set them.
fn config_json(
    preset: Preset,
    d: &Dims,
    features: &Features,
    norm_map: &serde_json::Value,
) -> serde_json::Value {
    // Two objects: one is past serde_json's macro recursion limit.
    let first = json!({
        "type": "smolvla",
        "n_obs_steps": 1,
        "input_features": features_json(features),
        "output_features": action_json(features),
        "device": "cpu",
        "use_amp": false,
        "use_peft": false,
        "push_to_hub": true,
        "repo_id": null,
        "private": null,
        "tags": null,
        "license": null,
        "pretrained_path": null,
        "pretrained_revision": null,
        "chunk_size": 50,
        "n_action_steps": 50,
        "normalization_mapping": norm_map,
        "max_state_dim": MAX_DIM,
        "max_action_dim": MAX_DIM,
        "resize_imgs_with_padding": [d.image, d.image],
        "empty_cameras": 0,
        "adapt_to_pi_aloha": false,
        "use_delta_joint_actions_aloha": false,
        "tokenizer_max_length": TOKENIZER_MAX_LENGTH,
        "num_steps": 10,
        "use_cache": true,
        "freeze_vision_encoder": true,
        "train_expert_only": true,
        "train_state_proj": true,
        "optimizer_lr": 0.0001,
        "optimizer_betas": [0.9, 0.95],
        "optimizer_eps": 1e-08,
        "optimizer_weight_decay": 1e-10,
        "optimizer_grad_clip_norm": 10,
        "scheduler_warmup_steps": 1000,
        "scheduler_decay_steps": 30000,
        "scheduler_decay_lr": 2.5e-06,
    });
    let second = json!({
        "vlm_model_name": VLM_NAME,
        // smolvla_base's value; the smaller presets' VLM has no pretrained weights.
        "load_vlm_weights": preset == Preset::Full,
        "add_image_special_tokens": false,
        "attention_mode": "cross_attn",
        "prefix_length": -1,
        "pad_language_to": "max_length",
        "num_expert_layers": -1,
        "num_vlm_layers": d.text_depth,
        "self_attn_every_n_layers": SELF_ATTN_EVERY_N_LAYERS,
        "expert_width_multiplier": 0.75,
        "min_period": 0.004,
        "max_period": 4.0,
        "rtc_config": null,
        "compile_model": false,
        "compile_mode": "max-autotune",
    });
    let mut all = first;
    if let (Some(a), serde_json::Value::Object(b)) = (all.as_object_mut(), second) {
        a.extend(b);
    }
    all
}

/// SmolVLM's special tokens at the ids of the tiny fixture's tokenizer (the real
/// SmolLM2 vocabulary has them elsewhere; only their names matter to the loader).
const SPECIAL_TOKENS: [&str; 7] = [
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<fake_token_around_image>",
    "<image>",
    "<global-img>",
    "<end_of_utterance>",
];

/// Words the tokenizer gets merges for (so a task is a few tokens, as with SmolLM2, not
/// one per character), in priority order until the vocabulary is full.
const WORDS: [&str; 42] = [
    "the", "pick", "up", "red", "cube", "and", "place", "it", "in", "box", "put", "on", "blue",
    "green", "block", "grasp", "at", "degrees", "to", "of", "a", "move", "push", "open", "close",
    "drawer", "left", "right", "top", "bottom", "table", "bowl", "plate", "mug", "yellow", "pot",
    "stove", "Pick", "Put", "Move", "Open", "Push",
];

/// GPT-2's byte-to-unicode table (byte-level BPE's alphabet): printable Latin-1 bytes stand
/// for themselves, the rest for U+0100 on.
fn byte_chars() -> Vec<char> {
    let printable = |b: u32| (33..=126).contains(&b) || (161..=172).contains(&b) || b >= 174;
    let mut next = 256;
    (0u32..256)
        .map(|b| {
            if printable(b) {
                char::from_u32(b).expect("Latin-1")
            } else {
                next += 1;
                char::from_u32(next - 1).expect("below U+0200")
            }
        })
        .collect()
}

/// A byte-level BPE `tokenizer.json` shaped like SmolLM2's (individual digits, byte-level
/// pre-tokenizer and decoder, no BOS or EOS added; LeRobot pads with `<|im_end|>`, which
/// the server drops): [`SPECIAL_TOKENS`] at 0..=6, the 256 bytes, and merges spelling
/// `Ġ` + each of [`WORDS`] (a word after a space), then the bare words, every id below
/// `min(vocab, 512)`. Any text tokenizes (there are no unknown bytes).
fn tokenizer_json(vocab_size: usize) -> serde_json::Value {
    let cap = vocab_size.min(512);
    let mut vocab = serde_json::Map::new();
    let add = |t: String, vocab: &mut serde_json::Map<String, serde_json::Value>| {
        if vocab.contains_key(&t) {
            false
        } else {
            let id = vocab.len();
            vocab.insert(t, json!(id));
            true
        }
    };
    for t in SPECIAL_TOKENS {
        add(t.to_string(), &mut vocab);
    }
    for c in byte_chars() {
        add(c.to_string(), &mut vocab);
    }
    let mut merges: Vec<String> = Vec::new();
    // Every `Ġ` + word first: its merges then outrank any bare word's, so a word after a
    // space always ends as one token (bare merges such as `u p` would otherwise split
    // `Ġup` into `Ġ`, `up`). A bare word (the first of a prompt) may stay split.
    let spellings = WORDS
        .iter()
        .map(|w| format!("Ġ{w}"))
        .chain(WORDS.iter().map(|w| w.to_string()));
    'words: for spelled in spellings {
        let mut chars = spelled.chars();
        let mut left = chars.next().expect("a word").to_string();
        for c in chars {
            let merged = format!("{left}{c}");
            if !vocab.contains_key(&merged) {
                if vocab.len() >= cap {
                    break 'words;
                }
                merges.push(format!("{left} {c}"));
                add(merged.clone(), &mut vocab);
            }
            left = merged;
        }
    }
    let added: Vec<serde_json::Value> = SPECIAL_TOKENS
        .iter()
        .enumerate()
        .map(|(id, t)| {
            json!({"id": id, "content": t, "single_word": false, "lstrip": false,
                "rstrip": false, "normalized": false, "special": true})
        })
        .collect();
    json!({
        "version": "1.0",
        "truncation": null,
        "padding": null,
        "added_tokens": added,
        "normalizer": null,
        "pre_tokenizer": {"type": "Sequence", "pretokenizers": [
            {"type": "Digits", "individual_digits": true},
            {"type": "ByteLevel", "add_prefix_space": false, "trim_offsets": true, "use_regex": true}
        ]},
        "post_processor": null,
        "decoder": {"type": "ByteLevel", "add_prefix_space": true, "trim_offsets": true, "use_regex": true},
        "model": {"type": "BPE", "dropout": null, "unk_token": null,
            "continuing_subword_prefix": null, "end_of_word_suffix": null, "fuse_unk": false,
            "byte_fallback": false, "ignore_merges": false, "vocab": vocab, "merges": merges}
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lerobot_sizes() {
        // int(64 * 0.75) = 48 -> 256; smolvla_base: 720 -> 2048.
        assert_eq!((expert_width(64), intermediate_size(48)), (48, 256));
        assert_eq!((expert_width(960), intermediate_size(720)), (720, 2048));
        assert_eq!((expert_width(480), intermediate_size(360)), (360, 1024));
    }

    #[test]
    fn the_tokenizer_spells_tasks_in_few_tokens_below_the_vocabulary() {
        let text = serde_json::to_string(&tokenizer_json(512)).unwrap();
        let tok: tokenizers::Tokenizer = text.parse().unwrap();
        assert!(tok.get_vocab_size(true) <= 512);
        let small: tokenizers::Tokenizer = serde_json::to_string(&tokenizer_json(300))
            .unwrap()
            .parse()
            .unwrap();
        assert_eq!(small.get_vocab_size(true), 300);
        for (t, id) in SPECIAL_TOKENS.iter().zip(0..) {
            assert_eq!(tok.token_to_id(t), Some(id));
        }
        let enc = tok.encode("pick up the red cube\n", true).unwrap();
        assert_eq!(
            enc.get_tokens(),
            ["pick", "Ġup", "Ġthe", "Ġred", "Ġcube", "Ċ"],
            "{:?}",
            enc.get_tokens()
        );
        let enc = tok
            .encode("grasp the blue block at 45 degrees; naïve\n", true)
            .unwrap();
        assert!(enc.get_ids().iter().all(|&i| i < 512));
        assert_eq!(
            tok.decode(enc.get_ids(), false).unwrap().trim_start(),
            "grasp the blue block at 45 degrees; naïve\n"
        );
    }
}
