//! `vla-attc inspect --model DIR`: what a checkpoint is, what a robot must send, what comes
//! back, what is missing, and a ten-line Python client for it. The first thing a user with
//! their own checkpoint runs; it reads `config.json` first, so a checkpoint that does not
//! load still gets its contract printed beside the reason.

use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use serde_json::json;

use crate::model::config::LeRobotConfig;
use crate::model::processor::{build_prompt, NormMode};
use crate::model::weights::Weights;
use crate::model::{LoadOptions, Policy, PolicyKind};

#[derive(Debug, Args)]
pub struct InspectArgs {
    /// A LeRobot checkpoint directory (`config.json`, `model.safetensors`, processors).
    #[arg(long, value_name = "DIR", env = "VLA_ATTC_MODEL")]
    pub model: PathBuf,
    /// A `tokenizer.json` to use instead of the checkpoint's (as `serve --tokenizer`).
    #[arg(long, value_name = "FILE", env = "VLA_ATTC_TOKENIZER")]
    pub tokenizer: Option<PathBuf>,
    /// Print one JSON object instead of the text report.
    #[arg(long)]
    pub json: bool,
}

fn mode_name(m: NormMode) -> &'static str {
    match m {
        NormMode::Identity => "IDENTITY",
        NormMode::MeanStd => "MEAN_STD",
        NormMode::MinMax => "MIN_MAX",
        NormMode::Quantiles => "QUANTILES",
        NormMode::Quantile10 => "QUANTILE10",
    }
}

/// The report as JSON: `checkpoint`, `send`, `returns`, `missing`, `load_error`.
pub fn report(args: &InspectArgs) -> anyhow::Result<serde_json::Value> {
    let dir = &args.model;
    let cfg = LeRobotConfig::load(dir).with_context(|| format!("{}", dir.display()))?;
    let cameras: Vec<serde_json::Value> = cfg
        .input_features
        .iter()
        .filter(|(_, f)| f.kind == "VISUAL")
        .map(|(k, f)| json!({"key": k, "shape_chw": f.shape}))
        .collect();
    let mut missing: Vec<String> = Vec::new();
    let weights = Weights::load(&dir.join("model.safetensors"));
    let stored = weights.as_ref().map(|w| w.stored()).unwrap_or_default();
    let params = weights.as_ref().map_or(0, |w| w.value_count());
    let policy = Policy::load(
        dir,
        &LoadOptions {
            tokenizer: args.tokenizer.clone(),
            ..Default::default()
        },
    );
    let mut out = json!({
        "checkpoint": {
            "dir": dir.display().to_string(),
            "type": cfg.kind,
            "parameters": params,
            "stored_dtypes": stored,
            "f32_bytes_in_memory": super::memory::cpu_bytes(params),
        },
        "send": {"cameras": cameras},
    });
    match &policy {
        Ok(p) => {
            let info = p.info();
            let vlm = p.vlm_dims();
            let (state_mode, action_mode) = p.normalization();
            out["checkpoint"]["vlm"] = json!({
                "width": vlm.width, "layers": vlm.depth, "heads": vlm.heads,
                "kv_heads": vlm.kv_heads, "head_dim": vlm.head_dim,
            });
            out["checkpoint"]["fingerprint"] = json!(p.fingerprint());
            out["send"]["image_size"] = json!(info.image_size);
            out["send"]["image_pad"] = json!(format!("{:?}", info.image_pad));
            out["send"]["state_dim"] = json!(info.state_dim);
            out["send"]["state_normalization"] = json!(mode_name(state_mode));
            let prompt = build_prompt(info.kind, "{task}", &[]).replace(
                "State: ;",
                &format!("State: <{} bins of the normalized state>;", info.state_dim),
            );
            out["send"]["prompt_format"] = json!(prompt);
            out["send"]["tokenizer"] = json!(p.has_tokenizer());
            out["send"]["max_prompt_tokens"] = json!(info.tokenizer_max_length);
            out["returns"] = json!({
                "horizon": info.horizon,
                "action_dim": info.action_dim,
                "action_normalization": mode_name(action_mode),
                "units": "the robot's (unnormalized with the checkpoint's stats)",
                "default_steps": info.default_steps,
            });
            if !p.has_tokenizer() {
                missing.push(
                    "tokenizer.json: clients must send token_ids, or start serve with --tokenizer FILE"
                        .into(),
                );
            }
            if info.kind == PolicyKind::SmolVla && cfg.smolvla.empty_cameras == 0 {
                missing.push(
                    "a camera the robot does not send is dropped from the prefix (empty_cameras 0, as LeRobot)"
                        .into(),
                );
            }
        }
        Err(e) => {
            out["load_error"] = json!(e.to_string());
        }
    }
    if let Err(e) = &weights {
        missing.push(format!("model.safetensors: {e}"));
    }
    out["missing"] = json!(missing);
    Ok(out)
}

/// The ten-line Python client for a checkpoint with these camera keys and sizes.
fn python_snippet(r: &serde_json::Value) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "import numpy as np");
    let _ = writeln!(s, "from vla_attc_client import PolicyClient");
    let _ = writeln!(s, "client = PolicyClient(\"localhost:50051\")");
    let _ = writeln!(s, "obs = {{");
    for c in r["send"]["cameras"].as_array().into_iter().flatten() {
        let shape = &c["shape_chw"];
        let (h, w) = (
            shape[1].as_u64().unwrap_or(224),
            shape[2].as_u64().unwrap_or(224),
        );
        let _ = writeln!(
            s,
            "    \"{}\": np.zeros(({h}, {w}, 3), np.uint8),  # HWC uint8 RGB, any size",
            c["key"].as_str().unwrap_or("")
        );
    }
    let state = r["send"]["state_dim"].as_u64().unwrap_or(0);
    let _ = writeln!(
        s,
        "    \"observation.state\": np.zeros({state}, np.float32),  # robot units"
    );
    let _ = writeln!(s, "    \"task\": \"pick up the cube\",\n}}");
    let _ = writeln!(s, "r = client.act(obs, mode=\"auto\")");
    let _ = write!(
        s,
        "print(r.actions.shape)  # ({}, {})",
        r["returns"]["horizon"], r["returns"]["action_dim"]
    );
    s
}

fn text(r: &serde_json::Value) -> String {
    let c = &r["checkpoint"];
    let mut s = String::new();
    let _ = writeln!(s, "checkpoint  {}", c["dir"].as_str().unwrap_or(""));
    let _ = writeln!(
        s,
        "  type {}, {:.1} M parameters used (stored as {}), {:.0} MB in memory as f32",
        c["type"].as_str().unwrap_or("?"),
        c["parameters"].as_f64().unwrap_or(0.0) / 1e6,
        c["stored_dtypes"],
        c["f32_bytes_in_memory"].as_f64().unwrap_or(0.0) / 1e6
    );
    if let Some(v) = c.get("vlm") {
        let _ = writeln!(
            s,
            "  VLM {} wide, {} layers, {} heads / {} KV heads of dim {}",
            v["width"], v["layers"], v["heads"], v["kv_heads"], v["head_dim"]
        );
    }
    let _ = writeln!(s, "a robot sends");
    for cam in r["send"]["cameras"].as_array().into_iter().flatten() {
        let _ = writeln!(
            s,
            "  {}  declared {} (any size: resized with padding to {} px)",
            cam["key"].as_str().unwrap_or(""),
            cam["shape_chw"],
            r["send"]["image_size"]
        );
    }
    if r["send"].get("state_dim").is_some() {
        let _ = writeln!(
            s,
            "  observation.state  {} values, robot units ({} inside)",
            r["send"]["state_dim"],
            r["send"]["state_normalization"].as_str().unwrap_or("")
        );
        let _ = writeln!(
            s,
            "  task  a string; the model reads {:?}, at most {} tokens",
            r["send"]["prompt_format"].as_str().unwrap_or(""),
            r["send"]["max_prompt_tokens"]
        );
        let ret = &r["returns"];
        let _ = writeln!(s, "it returns");
        let _ = writeln!(
            s,
            "  actions [{}, {}] in robot units ({} unnormalized), {} Euler steps by default",
            ret["horizon"],
            ret["action_dim"],
            ret["action_normalization"].as_str().unwrap_or(""),
            ret["default_steps"]
        );
    }
    let missing = r["missing"].as_array().cloned().unwrap_or_default();
    if !missing.is_empty() {
        let _ = writeln!(s, "missing or unknown");
        for m in missing {
            let _ = writeln!(s, "  {}", m.as_str().unwrap_or(""));
        }
    }
    if let Some(e) = r.get("load_error") {
        let _ = writeln!(s, "cannot load: {}", e.as_str().unwrap_or(""));
    } else {
        let _ = writeln!(s, "python (pip install clients/python):");
        for line in python_snippet(r).lines() {
            let _ = writeln!(s, "  {line}");
        }
    }
    s
}

/// Prints the report; fails (exit 1) when the checkpoint does not load.
pub fn inspect(args: InspectArgs) -> anyhow::Result<()> {
    let r = report(&args)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        print!("{}", text(&r));
    }
    if let Some(e) = r.get("load_error") {
        anyhow::bail!("{} does not load: {}", args.model.display(), e);
    }
    Ok(())
}
