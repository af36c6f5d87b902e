//! Loader fallbacks and load errors, on the LeRobot PI0 fixture with its tensors rewritten
//! in the test.

mod common;

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use common::{fixture_dir, max_abs_diff, Golden};
use vla_attc::model::config::{LeRobotConfig, Sidecar};
use vla_attc::model::weights::Weights;
use vla_attc::model::{LoadOptions, ModelError, Policy};

const EMBED: &str =
    "model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight";
const LM_HEAD: &str = "model.paligemma_with_expert.paligemma.lm_head.weight";

fn raw() -> HashMap<String, Tensor> {
    candle_core::safetensors::load(
        fixture_dir("tiny_pi0").join("model.safetensors"),
        &Device::Cpu,
    )
    .unwrap()
}

fn build(raw: HashMap<String, Tensor>) -> Result<Policy, ModelError> {
    let dir = fixture_dir("tiny_pi0");
    let cfg = LeRobotConfig::load(&dir).unwrap();
    let side = Sidecar::load(&dir).unwrap();
    let w = Weights::from_tensors(raw, Path::new("rewritten.safetensors"))?;
    Policy::from_parts(&dir, &cfg, side.as_ref(), &w, &LoadOptions::default())
}

/// Row 0's final unnormalized actions.
fn actions(p: &Policy) -> Vec<f32> {
    let g = Golden::load("tiny_pi0");
    let obs = p.preprocess(&g.observation(0)).unwrap();
    let ctx = p.prefill(&obs).unwrap();
    let out = p.sample(&ctx, &g.row_f32("in.noise", 0), 1, 10).unwrap();
    p.unnormalize_actions(&p.slice_actions(&out, 1))
}

fn golden_actions() -> Vec<f32> {
    Golden::load("tiny_pi0").row_f32("out.actions", 0)
}

#[test]
fn keys_without_the_model_prefix_load_the_same() {
    let stripped = raw()
        .into_iter()
        .map(|(k, v)| (k.strip_prefix("model.").unwrap().to_string(), v))
        .collect();
    let a = actions(&build(stripped).unwrap());
    assert!(max_abs_diff(&a, &golden_actions()) < 1e-4);
}

#[test]
fn missing_embed_tokens_falls_back_to_the_lm_head() {
    let mut t = raw();
    let embed = t.remove(EMBED).unwrap();
    // The fixture's lm_head is an untied random tensor; put the real embedding there so the
    // golden actions are reachable only through the fallback.
    t.insert(LM_HEAD.to_string(), embed);
    let a = actions(&build(t).unwrap());
    assert!(max_abs_diff(&a, &golden_actions()) < 1e-4);

    let mut t = raw();
    t.remove(EMBED);
    let b = actions(&build(t).unwrap());
    assert!(
        max_abs_diff(&b, &golden_actions()) > 1e-3,
        "the untied lm_head must change the result"
    );
}

#[test]
fn bf16_tensors_load_and_compute_in_f32() {
    let bf16: HashMap<String, Tensor> = raw()
        .into_iter()
        .map(|(k, v)| (k, v.to_dtype(DType::BF16).unwrap()))
        .collect();
    let rounded: HashMap<String, Tensor> = bf16
        .iter()
        .map(|(k, v)| (k.clone(), v.to_dtype(DType::F32).unwrap()))
        .collect();
    let a = actions(&build(bf16).unwrap());
    let b = actions(&build(rounded).unwrap());
    assert_eq!(
        a, b,
        "BF16 storage must compute exactly as its f32 widening"
    );
    // bf16 rounding moves the tiny model's actions, but not far.
    assert!(max_abs_diff(&a, &golden_actions()) < 0.5);
}

#[test]
fn a_missing_tensor_names_the_key_and_shape() {
    let mut t = raw();
    let key = "model.paligemma_with_expert.gemma_expert.model.layers.2.mlp.up_proj.weight";
    t.remove(key);
    match build(t) {
        Err(ModelError::MissingTensor { key: k, expected }) => {
            assert_eq!(k, key.strip_prefix("model.").unwrap());
            assert_eq!(expected, vec![128, 64]);
        }
        other => panic!("expected MissingTensor, got {:?}", other.err()),
    }
}

#[test]
fn a_misshaped_tensor_names_the_key_and_both_shapes() {
    let mut t = raw();
    let key = "model.action_out_proj.weight";
    t.insert(
        key.to_string(),
        Tensor::zeros((31, 64), DType::F32, &Device::Cpu).unwrap(),
    );
    let err = build(t).err().expect("must fail");
    let msg = err.to_string();
    assert!(matches!(err, ModelError::TensorShape { .. }), "{msg}");
    assert!(
        msg.contains("action_out_proj.weight")
            && msg.contains("[32, 64]")
            && msg.contains("[31, 64]"),
        "{msg}"
    );
}

#[test]
fn an_integer_tensor_is_rejected_with_its_key() {
    let mut t = raw();
    t.insert(
        "model.state_proj.bias".to_string(),
        Tensor::zeros(64, DType::U32, &Device::Cpu).unwrap(),
    );
    let msg = build(t).err().expect("must fail").to_string();
    assert!(
        msg.contains("state_proj.bias") && msg.contains("U32"),
        "{msg}"
    );
}

fn copy_fixture() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for e in std::fs::read_dir(fixture_dir("tiny_pi0")).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), dir.path().join(e.file_name())).unwrap();
    }
    dir
}

#[test]
fn file_level_errors_name_the_file() {
    let cases: &[(&str, &str)] = &[
        ("config.json", "config.json"),
        ("model.safetensors", "model.safetensors"),
        ("policy_preprocessor.json", "policy_preprocessor.json"),
        (
            "policy_postprocessor_step_0_unnormalizer_processor.safetensors",
            "unnormalizer_processor.safetensors",
        ),
    ];
    for (remove, needle) in cases {
        let dir = copy_fixture();
        std::fs::remove_file(dir.path().join(remove)).unwrap();
        let msg = match Policy::load(dir.path(), &LoadOptions::default()) {
            Err(e) => e.to_string(),
            Ok(_) => panic!("loading without {remove} must fail"),
        };
        assert!(msg.contains(needle), "removing {remove}: {msg}");
    }
    // A truncated weights file and an unsupported policy type.
    let dir = copy_fixture();
    std::fs::write(
        dir.path().join("model.safetensors"),
        b"\x10\x00\x00\x00\x00\x00\x00\x00{}",
    )
    .unwrap();
    let msg = Policy::load(dir.path(), &LoadOptions::default())
        .err()
        .unwrap()
        .to_string();
    assert!(msg.contains("model.safetensors"), "{msg}");
    let dir = copy_fixture();
    let cfg = std::fs::read_to_string(dir.path().join("config.json")).unwrap();
    std::fs::write(
        dir.path().join("config.json"),
        cfg.replace("\"pi0\"", "\"act\""),
    )
    .unwrap();
    let msg = Policy::load(dir.path(), &LoadOptions::default())
        .err()
        .unwrap()
        .to_string();
    assert!(msg.contains("\"act\"") && msg.contains("pi05"), "{msg}");
    // A wrong head count in the sidecar is caught against the shapes.
    let dir = copy_fixture();
    std::fs::write(
        dir.path().join("vla_attc.json"),
        r#"{"vlm": {"num_heads": 3}}"#,
    )
    .unwrap();
    let msg = Policy::load(dir.path(), &LoadOptions::default())
        .err()
        .unwrap()
        .to_string();
    assert!(msg.contains("3 heads"), "{msg}");
    // A zero head count is refused naming the key, not a division by zero.
    std::fs::write(
        dir.path().join("vla_attc.json"),
        r#"{"vlm": {"num_kv_heads": 0}}"#,
    )
    .unwrap();
    let msg = Policy::load(dir.path(), &LoadOptions::default())
        .err()
        .unwrap()
        .to_string();
    assert!(
        msg.contains("vlm.num_kv_heads") && msg.contains("at least 1"),
        "{msg}"
    );
}

#[test]
fn an_explicit_tokenizer_file_is_used_and_a_missing_one_is_an_error() {
    let dir = copy_fixture();
    let tok = dir.path().join("tokenizer.json");
    let moved = dir.path().join("my_tokenizer.json");
    std::fs::rename(&tok, &moved).unwrap();
    let p = Policy::load(dir.path(), &LoadOptions::default()).unwrap();
    assert!(!p.has_tokenizer());
    let g = Golden::load("tiny_pi0");
    let err = p.preprocess(&g.observation(0)).err().unwrap().to_string();
    assert!(err.contains("token_ids"), "{err}");
    let opts = LoadOptions {
        tokenizer: Some(moved),
        ..LoadOptions::default()
    };
    let p = Policy::load(dir.path(), &opts).unwrap();
    assert!(max_abs_diff(&actions(&p), &golden_actions()) < 1e-4);
    let opts = LoadOptions {
        tokenizer: Some(dir.path().join("nope.json")),
        ..LoadOptions::default()
    };
    assert!(Policy::load(dir.path(), &opts)
        .err()
        .unwrap()
        .to_string()
        .contains("nope.json"));
}

/// The file-backed weights (header read up front, each tensor read on demand) hand out
/// exactly the tensors of the whole-file reader, for f32 and bf16 storage and placements.
#[test]
fn tensors_read_on_demand_equal_the_whole_file_reader() {
    use vla_attc::model::{Placement, Precision};
    let dir = tempfile::tempdir().unwrap();
    let bf16_path = dir.path().join("bf16.safetensors");
    let bf16: HashMap<String, Tensor> = raw()
        .into_iter()
        .map(|(k, v)| (k, v.to_dtype(DType::BF16).unwrap()))
        .collect();
    candle_core::safetensors::save(&bf16, &bf16_path).unwrap();
    let f32_path = fixture_dir("tiny_pi0").join("model.safetensors");
    for (path, precision) in [
        (&f32_path, Precision::F32),
        (&bf16_path, Precision::F32),
        (&f32_path, Precision::Bf16),
        (&bf16_path, Precision::Bf16),
    ] {
        let placement = Placement {
            device: Device::Cpu,
            precision,
        };
        let lazy = Weights::load_on(path, &placement).unwrap();
        let all = candle_core::safetensors::load(path, &Device::Cpu).unwrap();
        let keys: Vec<String> = all
            .keys()
            .map(|k| k.strip_prefix("model.").unwrap_or(k).to_string())
            .filter(|k| !k.ends_with("lm_head.weight"))
            .collect();
        let eager = Weights::from_tensors_on(all, path, &placement).unwrap();
        assert_eq!(lazy.fingerprint(), eager.fingerprint());
        assert!(keys.len() > 50);
        for k in &keys {
            let shape = eager.shape(k).unwrap();
            assert_eq!(lazy.shape(k).unwrap(), shape);
            let (a, b) = (lazy.get(k, &shape).unwrap(), eager.get(k, &shape).unwrap());
            assert_eq!(a.dtype(), b.dtype(), "{k}");
            let (a, b) = (
                a.to_dtype(DType::F32).unwrap().flatten_all().unwrap(),
                b.to_dtype(DType::F32).unwrap().flatten_all().unwrap(),
            );
            assert_eq!(
                a.to_vec1::<f32>().unwrap(),
                b.to_vec1::<f32>().unwrap(),
                "{k}"
            );
        }
        assert_eq!(
            lazy.count_layers("paligemma_with_expert.gemma_expert.model.layers"),
            4
        );
    }
}

#[test]
fn a_file_shorter_than_its_header_says_is_an_error_naming_it() {
    let dir = copy_fixture();
    let path = dir.path().join("model.safetensors");
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() - 100]).unwrap();
    let msg = Policy::load(dir.path(), &LoadOptions::default())
        .err()
        .unwrap()
        .to_string();
    assert!(msg.contains("model.safetensors"), "{msg}");
}

/// The SmolVLA fixture built with its config and sidecar rewritten by `edit`, and its
/// expert cut to the first `expert_layers` layers.
fn smolvla_with(
    expert_layers: usize,
    edit: impl FnOnce(&mut LeRobotConfig, &mut Option<Sidecar>),
) -> Result<Policy, ModelError> {
    let dir = fixture_dir("tiny_smolvla");
    let mut cfg = LeRobotConfig::load(&dir).unwrap();
    let mut side = Sidecar::load(&dir).unwrap();
    edit(&mut cfg, &mut side);
    let mut raw =
        candle_core::safetensors::load(dir.join("model.safetensors"), &Device::Cpu).unwrap();
    raw.retain(|k, _| {
        let Some(rest) = k.strip_prefix("model.vlm_with_expert.lm_expert.layers.") else {
            return true;
        };
        let i: usize = rest.split('.').next().unwrap().parse().unwrap();
        i < expert_layers
    });
    let w = Weights::from_tensors(raw, Path::new("rewritten.safetensors"))?;
    Policy::from_parts(&dir, &cfg, side.as_ref(), &w, &LoadOptions::default())
}

fn checkpoint_error(r: Result<Policy, ModelError>) -> String {
    match r {
        Err(e @ ModelError::Checkpoint { .. }) => e.to_string(),
        Err(e) => panic!("expected a checkpoint error, got {e}"),
        Ok(_) => panic!("expected a checkpoint error, it loaded"),
    }
}

// Real SmolVLA checkpoints name their VLM instead of holding its config: an unknown one
// with no sidecar is refused with the value that is missing and where to give it.
#[test]
fn a_smolvla_checkpoint_with_an_unknown_backbone_and_no_sidecar_says_what_to_write() {
    let msg = checkpoint_error(smolvla_with(4, |cfg, side| {
        cfg.smolvla.vlm_model_name = Some("someone/unknown-vlm".into());
        *side = None;
    }));
    assert!(msg.contains("vision.num_attention_heads"), "{msg}");
    assert!(
        msg.contains("someone/unknown-vlm") && msg.contains("vla_attc.json"),
        "{msg}"
    );
}

// Settings LeRobot itself crashes on are refused (fixture README, "Gotchas"): fewer expert
// layers than VLM layers under self-attention, and weights whose k/v shapes do not fit the
// attention path the config picks.
#[test]
fn smolvla_settings_lerobot_cannot_run_are_refused() {
    let msg = checkpoint_error(smolvla_with(2, |cfg, _| {
        cfg.smolvla.attention_mode = Some("self_attn".into());
        cfg.smolvla.num_expert_layers = 2;
    }));
    assert!(msg.contains("crashes"), "{msg}");
    let msg = checkpoint_error(smolvla_with(4, |cfg, _| {
        cfg.smolvla.attention_mode = Some("self_attn".into());
    }));
    assert!(msg.contains("k_proj") && msg.contains("layer 1"), "{msg}");
    // 4 VLM layers over 2 expert layers with cross attention every 4 layers runs in
    // LeRobot: VLM layer 0 self (expert 0), 1 and 3 pass through, 2 cross (expert 1).
    let p = smolvla_with(2, |cfg, _| {
        cfg.smolvla.num_expert_layers = 2;
        cfg.smolvla.self_attn_every_n_layers = 4;
    })
    .unwrap();
    let g = Golden::load("tiny_smolvla");
    let ctx = p
        .prefill(&p.preprocess(&g.observation(0)).unwrap())
        .unwrap();
    let out = p.sample(&ctx, &g.row_f32("in.noise", 0), 1, 10).unwrap();
    assert!(out.iter().all(|v| v.is_finite()));
    let full = golden_of("tiny_smolvla");
    assert!(
        max_abs_diff(&out, &full) > 1e-3,
        "the skipped layers changed nothing"
    );
}

fn golden_of(kind: &str) -> Vec<f32> {
    Golden::load(kind).row_f32("out.actions_padded_norm", 0)
}

// `inspect`: the contract of a checkpoint that loads, and of one that does not (beside the
// reason, exit 1).
#[test]
fn inspect_reports_the_contract_and_the_reason_a_checkpoint_does_not_load() {
    let run = |dir: &Path| {
        std::process::Command::new(env!("CARGO_BIN_EXE_vla-attc"))
            .args(["inspect", "--json", "--model"])
            .arg(dir)
            .env_remove("VLA_ATTC_TOKENIZER")
            .output()
            .unwrap()
    };
    let out = run(&fixture_dir("tiny_smolvla"));
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["checkpoint"]["type"], "smolvla");
    assert_eq!(
        r["checkpoint"]["parameters"], 452_352,
        "without the unused lm_head"
    );
    assert_eq!(r["send"]["state_dim"], 6);
    assert_eq!(r["send"]["cameras"][1]["key"], "observation.images.camera2");
    assert_eq!(
        r["send"]["cameras"][1]["shape_chw"],
        serde_json::json!([3, 160, 120])
    );
    assert_eq!(r["returns"]["horizon"], 50);
    assert_eq!(r["returns"]["action_dim"], 6);

    // The same checkpoint naming an unknown VLM and without its sidecar.
    let dir = tempfile::tempdir().unwrap();
    for f in std::fs::read_dir(fixture_dir("tiny_smolvla")).unwrap() {
        let f = f.unwrap().path();
        let name = f.file_name().unwrap().to_owned();
        if f.is_file() && name != "vla_attc.json" {
            std::fs::copy(&f, dir.path().join(name)).unwrap();
        }
    }
    let cfg = dir.path().join("config.json");
    let text = std::fs::read_to_string(&cfg).unwrap().replace(
        "HuggingFaceTB/SmolVLM2-500M-Video-Instruct",
        "someone/unknown-vlm",
    );
    std::fs::write(&cfg, text).unwrap();
    let out = run(dir.path());
    assert!(!out.status.success());
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["send"]["cameras"].as_array().unwrap().len(), 2);
    let e = r["load_error"].as_str().unwrap();
    assert!(
        e.contains("vla_attc.json") && e.contains("num_attention_heads"),
        "{e}"
    );
}
