//! Model configuration: the parts of LeRobot's `config.json` we need, the `vla_attc.json`
//! sidecar, and the architecture dims, which are inferred from tensor shapes (head counts,
//! which shapes do not show, come from the Gemma variant or the sidecar).

use std::collections::BTreeMap;
use std::path::Path;

use serde::Deserialize;

use super::keys::{EXPERT, VISION as VIS, VLM};
use super::weights::Weights;
use super::{ModelError, PolicyKind, Result};

/// One feature of `input_features` / `output_features`.
#[derive(Debug, Clone, Deserialize)]
pub struct Feature {
    #[serde(rename = "type")]
    pub kind: String,
    pub shape: Vec<usize>,
}

/// LeRobot's `config.json` for `pi0` / `pi05` / `smolvla` (unknown fields are ignored).
#[derive(Debug, Clone, Deserialize)]
pub struct LeRobotConfig {
    #[serde(rename = "type")]
    pub kind: String,
    /// Insertion order matters (cameras are taken in config order), hence a Vec of pairs.
    #[serde(deserialize_with = "ordered_features")]
    pub input_features: Vec<(String, Feature)>,
    #[serde(deserialize_with = "ordered_features")]
    pub output_features: Vec<(String, Feature)>,
    #[serde(default = "default_variant")]
    pub paligemma_variant: String,
    #[serde(default = "default_expert_variant")]
    pub action_expert_variant: String,
    #[serde(default = "default_chunk")]
    pub chunk_size: usize,
    #[serde(default = "default_32")]
    pub max_state_dim: usize,
    #[serde(default = "default_32")]
    pub max_action_dim: usize,
    #[serde(default = "default_steps")]
    pub num_inference_steps: usize,
    #[serde(default = "default_min_period")]
    pub min_period: f64,
    #[serde(default = "default_max_period")]
    pub max_period: f64,
    #[serde(default)]
    pub image_resolution: Option<Vec<usize>>,
    #[serde(default)]
    pub tokenizer_max_length: Option<usize>,
    #[serde(default)]
    pub normalization_mapping: BTreeMap<String, String>,
    #[serde(default)]
    pub dtype: Option<String>,
    /// SmolVLA's fields (LeRobot's `SmolVLAConfig`; absent for PI).
    #[serde(flatten)]
    pub smolvla: SmolVlaFields,
}

/// The fields of LeRobot's `SmolVLAConfig` that shape the network or the prefix.
#[derive(Debug, Clone, Deserialize)]
pub struct SmolVlaFields {
    /// SmolVLA's name for the Euler step count.
    #[serde(default)]
    pub num_steps: Option<usize>,
    /// `[width, height]` the images are resized and padded to (`null`: not resized).
    #[serde(default)]
    pub resize_imgs_with_padding: Option<Vec<usize>>,
    #[serde(default)]
    pub empty_cameras: usize,
    #[serde(default)]
    pub vlm_model_name: Option<String>,
    #[serde(default)]
    pub load_vlm_weights: bool,
    #[serde(default)]
    pub add_image_special_tokens: bool,
    #[serde(default)]
    pub attention_mode: Option<String>,
    #[serde(default = "minus_one")]
    pub num_expert_layers: i64,
    #[serde(default = "minus_one")]
    pub num_vlm_layers: i64,
    #[serde(default = "minus_one")]
    pub self_attn_every_n_layers: i64,
    #[serde(default)]
    pub expert_width_multiplier: Option<f64>,
}

fn minus_one() -> i64 {
    -1
}

fn default_variant() -> String {
    "gemma_2b".into()
}
fn default_expert_variant() -> String {
    "gemma_300m".into()
}
fn default_chunk() -> usize {
    50
}
fn default_32() -> usize {
    32
}
fn default_steps() -> usize {
    10
}
fn default_min_period() -> f64 {
    4e-3
}
fn default_max_period() -> f64 {
    4.0
}

fn ordered_features<'de, D>(d: D) -> std::result::Result<Vec<(String, Feature)>, D::Error>
where
    D: serde::Deserializer<'de>,
{
    struct V;
    impl<'de> serde::de::Visitor<'de> for V {
        type Value = Vec<(String, Feature)>;
        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            f.write_str("a map of features")
        }
        fn visit_map<A: serde::de::MapAccess<'de>>(
            self,
            mut m: A,
        ) -> std::result::Result<Self::Value, A::Error> {
            let mut out = Vec::new();
            while let Some((k, v)) = m.next_entry::<String, Feature>()? {
                out.push((k, v));
            }
            Ok(out)
        }
    }
    d.deserialize_map(V)
}

/// The optional `vla_attc.json` sidecar with the head counts.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sidecar {
    #[serde(default)]
    pub vision: Option<SidecarVision>,
    #[serde(default)]
    pub vlm: Option<SidecarHeads>,
    #[serde(default)]
    pub expert: Option<SidecarHeads>,
}

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SidecarVision {
    pub num_attention_heads: Option<usize>,
    /// SmolVLA: these follow from tensor shapes and are only checked against them.
    pub image_size: Option<usize>,
    pub patch_size: Option<usize>,
    pub scale_factor: Option<usize>,
    /// SmolVLA's vision LayerNorm eps (PI: 1e-6).
    pub layer_norm_eps: Option<f32>,
}

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SidecarHeads {
    pub num_heads: Option<usize>,
    pub num_kv_heads: Option<usize>,
    /// SmolVLA: the head dim where it is not `q_proj` rows / heads.
    pub head_dim: Option<usize>,
    /// SmolVLA: the text model's RMSNorm eps.
    pub rms_norm_eps: Option<f32>,
    /// Accepted for completeness and not used: LeRobot's SmolVLA hard-codes RoPE base 10000
    /// whatever the VLM config says.
    pub rope_theta: Option<f64>,
}

/// SigLIP tower dims.
#[derive(Debug, Clone, PartialEq)]
pub struct VisionDims {
    pub width: usize,
    pub depth: usize,
    pub mlp: usize,
    pub heads: usize,
    pub patch: usize,
    pub image_size: usize,
    pub num_patches: usize,
    pub layer_norm_eps: f32,
}

/// One decoder stack's dims.
#[derive(Debug, Clone, PartialEq)]
pub struct DecoderDims {
    pub width: usize,
    pub depth: usize,
    pub mlp: usize,
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
}

/// Everything the network needs to be built.
#[derive(Debug, Clone)]
pub struct ArchConfig {
    pub kind: PolicyKind,
    pub vision: VisionDims,
    pub vlm: DecoderDims,
    pub expert: DecoderDims,
    pub vocab_size: usize,
    pub horizon: usize,
    pub max_state_dim: usize,
    pub max_action_dim: usize,
    pub min_period: f64,
    pub max_period: f64,
}

/// Default head counts of a Gemma variant: (heads, kv_heads). `gemma_2b`, `gemma_300m`
/// and openpi's `dummy` all use 8 query heads sharing 1 KV head; an unknown variant gets
/// the same unless the sidecar says otherwise.
fn variant_heads(_variant: &str) -> (usize, usize) {
    (8, 1)
}

/// Reads and parses a JSON file, naming the file in any error.
pub(crate) fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|source| ModelError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    serde_json::from_str(&text).map_err(|e| ModelError::Checkpoint {
        path: path.to_path_buf(),
        msg: format!("invalid JSON: {e}"),
    })
}

impl LeRobotConfig {
    pub fn load(dir: &Path) -> Result<Self> {
        read_json(&dir.join("config.json"))
    }

    pub fn policy_kind(&self, dir: &Path) -> Result<PolicyKind> {
        PolicyKind::from_name(&self.kind).ok_or_else(|| {
            let served: Vec<String> = PolicyKind::ALL
                .iter()
                .map(|k| format!("\"{}\"", k.as_str()))
                .collect();
            ModelError::Checkpoint {
                path: dir.join("config.json"),
                msg: format!(
                    "`type` is \"{}\"; this server serves {}",
                    self.kind,
                    served.join(", ")
                ),
            }
        })
    }

    /// Camera feature keys (`observation.images.*`) in config order.
    pub fn camera_keys(&self) -> Vec<String> {
        self.input_features
            .iter()
            .filter(|(_, f)| f.kind == "VISUAL")
            .map(|(k, _)| k.clone())
            .collect()
    }

    fn feature_dim(&self, dir: &Path, features: &[(String, Feature)], key: &str) -> Result<usize> {
        features
            .iter()
            .find(|(k, _)| k == key)
            .and_then(|(_, f)| f.shape.first().copied())
            .ok_or_else(|| ModelError::Checkpoint {
                path: dir.join("config.json"),
                msg: format!("missing feature `{key}` with a shape"),
            })
    }

    pub fn state_dim(&self, dir: &Path) -> Result<usize> {
        self.feature_dim(dir, &self.input_features, "observation.state")
    }

    pub fn action_dim(&self, dir: &Path) -> Result<usize> {
        self.feature_dim(dir, &self.output_features, "action")
    }
}

impl Sidecar {
    /// Reads `vla_attc.json` beside `config.json`, if present.
    pub fn load(dir: &Path) -> Result<Option<Self>> {
        let path = dir.join("vla_attc.json");
        if !path.exists() {
            return Ok(None);
        }
        let s: Sidecar = read_json(&path)?;
        let counts = [
            (
                "vision.num_attention_heads",
                s.vision.as_ref().and_then(|v| v.num_attention_heads),
            ),
            ("vlm.num_heads", s.vlm.as_ref().and_then(|v| v.num_heads)),
            (
                "vlm.num_kv_heads",
                s.vlm.as_ref().and_then(|v| v.num_kv_heads),
            ),
            (
                "expert.num_heads",
                s.expert.as_ref().and_then(|v| v.num_heads),
            ),
            (
                "expert.num_kv_heads",
                s.expert.as_ref().and_then(|v| v.num_kv_heads),
            ),
        ];
        if let Some((key, _)) = counts.iter().find(|(_, v)| *v == Some(0)) {
            return Err(ModelError::Checkpoint {
                path,
                msg: format!("`{key}` must be at least 1"),
            });
        }
        Ok(Some(s))
    }
}

fn decoder_dims(
    w: &Weights,
    prefix: &str,
    heads: (usize, usize),
    path: &Path,
) -> Result<DecoderDims> {
    let depth = w.count_layers(&format!("{prefix}.layers"));
    if depth == 0 {
        return Err(ModelError::MissingTensor {
            key: format!("{prefix}.layers.0.self_attn.q_proj.weight"),
            expected: vec![],
        });
    }
    let q = w.shape(&format!("{prefix}.layers.0.self_attn.q_proj.weight"))?;
    let k = w.shape(&format!("{prefix}.layers.0.self_attn.k_proj.weight"))?;
    let gate = w.shape(&format!("{prefix}.layers.0.mlp.gate_proj.weight"))?;
    let (n_heads, n_kv) = heads;
    if q.len() != 2 || k.len() != 2 || gate.len() != 2 || q[0] % n_heads != 0 {
        return Err(ModelError::Checkpoint {
            path: path.to_path_buf(),
            msg: format!(
                "`{prefix}` q_proj {q:?} is not divisible into {n_heads} heads (set the head count in vla_attc.json)"
            ),
        });
    }
    let head_dim = q[0] / n_heads;
    if k[0] != n_kv * head_dim || n_heads % n_kv != 0 {
        return Err(ModelError::Checkpoint {
            path: path.to_path_buf(),
            msg: format!(
                "`{prefix}` k_proj {k:?} does not match {n_kv} KV heads of dim {head_dim}"
            ),
        });
    }
    Ok(DecoderDims {
        width: q[1],
        depth,
        mlp: gate[0],
        heads: n_heads,
        kv_heads: n_kv,
        head_dim,
    })
}

impl ArchConfig {
    /// Infers the architecture from tensor shapes plus the head counts of the variant or
    /// the sidecar.
    pub fn infer(
        cfg: &LeRobotConfig,
        sidecar: Option<&Sidecar>,
        w: &Weights,
        dir: &Path,
    ) -> Result<Self> {
        let kind = cfg.policy_kind(dir)?;
        let path = w.path().to_path_buf();
        let pick = |side: Option<&SidecarHeads>, variant: &str| {
            let (h, kv) = variant_heads(variant);
            (
                side.and_then(|s| s.num_heads).unwrap_or(h),
                side.and_then(|s| s.num_kv_heads).unwrap_or(kv),
            )
        };
        let vlm_heads = pick(sidecar.and_then(|s| s.vlm.as_ref()), &cfg.paligemma_variant);
        let exp_heads = pick(
            sidecar.and_then(|s| s.expert.as_ref()),
            &cfg.action_expert_variant,
        );
        let vlm = decoder_dims(w, VLM, vlm_heads, &path)?;
        let expert = decoder_dims(w, EXPERT, exp_heads, &path)?;
        if vlm.head_dim != expert.head_dim
            || vlm.kv_heads != expert.kv_heads
            || vlm.depth != expert.depth
        {
            return Err(ModelError::Checkpoint {
                path,
                msg: format!(
                    "the VLM ({vlm:?}) and the action expert ({expert:?}) must share depth, KV heads and head dim"
                ),
            });
        }
        let patch = w.shape(&format!("{VIS}.embeddings.patch_embedding.weight"))?;
        let pos = w.shape(&format!("{VIS}.embeddings.position_embedding.weight"))?;
        let fc1 = w.shape(&format!("{VIS}.encoder.layers.0.mlp.fc1.weight"))?;
        let vis_depth = w.count_layers(&format!("{VIS}.encoder.layers"));
        if patch.len() != 4 || pos.len() != 2 || fc1.len() != 2 {
            return Err(ModelError::Checkpoint {
                path,
                msg: "unexpected SigLIP tensor ranks".into(),
            });
        }
        let vis_width = patch[0];
        // LeRobot's tiny `dummy` checkpoints use a 2-head SigLIP; real ones So400m's 16.
        let default_vis_heads = if cfg.paligemma_variant == "dummy" {
            2
        } else {
            16
        };
        let vis_heads = sidecar
            .and_then(|s| s.vision.as_ref())
            .and_then(|v| v.num_attention_heads)
            .unwrap_or(default_vis_heads);
        if vis_width % vis_heads != 0 {
            return Err(ModelError::Checkpoint {
                path,
                msg: format!("SigLIP width {vis_width} is not divisible into {vis_heads} heads"),
            });
        }
        let num_patches = pos[0];
        let side = (num_patches as f64).sqrt().round() as usize;
        if side * side != num_patches {
            return Err(ModelError::Checkpoint {
                path,
                msg: format!("{num_patches} position embeddings do not form a square grid"),
            });
        }
        let vision = VisionDims {
            width: vis_width,
            depth: vis_depth,
            mlp: fc1[0],
            heads: vis_heads,
            patch: patch[2],
            image_size: side * patch[2],
            num_patches,
            layer_norm_eps: 1e-6,
        };
        let embed = w.shape(&format!("{VLM}.embed_tokens.weight"))?;
        Ok(ArchConfig {
            kind,
            vision,
            vlm,
            expert,
            vocab_size: embed[0],
            horizon: cfg.chunk_size,
            max_state_dim: cfg.max_state_dim,
            max_action_dim: cfg.max_action_dim,
            min_period: cfg.min_period,
            max_period: cfg.max_period,
        })
    }
}
