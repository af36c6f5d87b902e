//! `make-tiny --kind pi0|pi05`: a random PI0 / PI0.5 checkpoint in the layout LeRobot
//! 0.6.1's `PI0Policy` / `PI05Policy.save_pretrained` writes (the `tiny_pi0` / `tiny_pi05`
//! fixtures'), with the `vla_attc.json` sidecar.

use std::collections::HashMap;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::json;

use super::common::{
    action_json, device_step, features_json, normalizer_step, save, tokenizer_json, tokenizer_step,
    write_json, write_postprocessor, write_stats, Features, Gen, MakeTinyOptions, Preset, IMAGE,
    MAX_DIM,
};
use crate::model::{PolicyKind, Result};

const PATCH: usize = 14;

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

/// Writes the checkpoint (the directory exists).
pub(super) fn write(opts: &MakeTinyOptions, features: &Features) -> Result<()> {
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
