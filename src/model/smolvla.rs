//! The SmolVLA family (LeRobot's `policies/smolvla`): SmolVLM's vision tower (SigLIP) and
//! pixel-shuffle connector, its Llama text model truncated to `num_vlm_layers`, and a
//! narrower Llama action expert that reads the prefix either jointly (self-attention layers:
//! the prefix K/V plus its own causal suffix) or through its own projection of the prefix
//! K/V (cross-attention layers, no attention among the actions).
//!
//! What differs from PI, all as LeRobot 0.6.1 computes it: image tokens are scaled by
//! sqrt(width); the state is the last prefix token (`state_proj`, a block of its own that
//! the images and the prompt do not see); action tokens are causal; cross layers put the
//! queries at positions `0..H` and do not rotate the projected keys; RoPE base 10000 with
//! LeRobot's `pos / timescale`; a missing camera is dropped unless `empty_cameras` keeps a
//! place for it. The fixture README's "tiny_smolvla" section spells out every rule.
//!
//! Real checkpoints do not contain the VLM's config, only its name (`vlm_model_name`): dims
//! come from tensor shapes, the rest (head counts, norm eps) from the `vla_attc.json`
//! sidecar or the table of known backbones ([`known_backbone`], docs/MODEL.md).

use candle_core::{DType, Device, Tensor};

use super::config::{DecoderDims, VisionDims};
use super::decoder::{apply_rope, attend, Decoder, Flavor, GroupPrefix};
use super::family::{
    camera_names, decoder_block_hidden, group_rows, padded_state, part, present_images,
    prompt_embeddings, row_groups, split_rows, time_embeddings, Loaded, Network, Source,
};
use super::image::Pad;
use super::layers::{softmax, split_heads, Linear, RmsNorm};
use super::prefix::{block_mask, PrefixContext};
use super::siglip::Siglip;
use super::weights::Weights;
use super::{ModelError, PolicyInfo, PolicyKind, PrefixLayout, PreparedObservation, Result};

const VISION: &str = "vlm_with_expert.vlm.model.vision_model";
const CONNECTOR: &str = "vlm_with_expert.vlm.model.connector.modality_projection.proj";
const TEXT: &str = "vlm_with_expert.vlm.model.text_model";
const EXPERT: &str = "vlm_with_expert.lm_expert";

/// What a known SmolVLM backbone's config says that tensor shapes do not show.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Backbone {
    pub vision_heads: usize,
    pub vision_layer_norm_eps: f32,
    pub text_heads: usize,
    pub text_kv_heads: usize,
    pub text_head_dim: usize,
    pub rms_norm_eps: f32,
}

/// The table of known backbones, by `vlm_model_name`. Values and their sources are in
/// docs/MODEL.md ("SmolVLA"); anything else needs the sidecar.
pub fn known_backbone(name: &str) -> Option<Backbone> {
    match name {
        "HuggingFaceTB/SmolVLM2-500M-Video-Instruct" => Some(Backbone {
            vision_heads: 12,
            vision_layer_norm_eps: 1e-6,
            text_heads: 15,
            text_kv_heads: 5,
            text_head_dim: 64,
            rms_norm_eps: 1e-5,
        }),
        _ => None,
    }
}

/// How a VLM layer's suffix pass reads the prefix.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Path {
    /// Joint attention over the prefix K/V and the suffix's own (causal) K/V.
    SelfAttn,
    /// Attention over the expert's projection of the prefix K/V only.
    Cross,
}

struct ExpertLayer {
    in_norm: RmsNorm,
    /// q alone (cross) or q, k, v stacked (self).
    q_or_qkv: Linear,
    /// Cross layers: the projections of the VLM's K/V (applied once, at prefill).
    cross_kv: Option<(Linear, Linear)>,
    o: Linear,
    post_norm: RmsNorm,
    gate_up: Linear,
    down: Linear,
}

/// A SmolVLA network.
pub(super) struct SmolVlaNet {
    vision: Siglip,
    vision_dims: VisionDims,
    scale_factor: usize,
    connector: Linear,
    vlm: Decoder,
    embed: Tensor,
    embed_scale: f64,
    /// `[<fake_token_around_image>, <global-img>]` and `[<fake_token_around_image>]`,
    /// embedded unscaled, when `add_image_special_tokens`.
    specials: Option<(Tensor, Tensor)>,
    empty_cameras: usize,
    state_proj: Linear,
    action_in: Linear,
    action_out: Linear,
    mlp_in: Linear,
    mlp_out: Linear,
    expert: Vec<ExpertLayer>,
    expert_dims: DecoderDims,
    expert_norm: RmsNorm,
    /// The expert's numerics (RoPE rule, SwiGLU, its RMSNorm eps).
    flavor: Flavor,
    /// Per VLM layer: the expert layer that runs there and how, or `None` (the suffix
    /// passes through unchanged).
    plan: Vec<Option<(usize, Path)>>,
    /// The causal mask of the action tokens `[H, H]`.
    causal: Tensor,
    min_period: f64,
    max_period: f64,
    max_state_dim: usize,
    device: Device,
}

fn bad(dir: &std::path::Path, msg: impl Into<String>) -> ModelError {
    ModelError::Checkpoint {
        path: dir.join("config.json"),
        msg: msg.into(),
    }
}

/// A 2-D tensor's shape, or the error naming it.
fn shape2(w: &Weights, key: &str) -> Result<[usize; 2]> {
    let s = w.shape(key)?;
    match s[..] {
        [a, b] => Ok([a, b]),
        _ => Err(ModelError::Checkpoint {
            path: w.path().to_path_buf(),
            msg: format!("`{key}` has shape {s:?}, expected a matrix"),
        }),
    }
}

/// Reads a head count from the sidecar, else the known backbone, else fails naming how to
/// give it.
fn sidecar_or_table<T: Copy>(
    value: Option<T>,
    from_table: Option<T>,
    key: &str,
    backbone: &str,
    dir: &std::path::Path,
) -> Result<T> {
    value.or(from_table).ok_or_else(|| {
        ModelError::Checkpoint {
            path: dir.join("vla_attc.json"),
            msg: format!(
                "`{key}` is not known: the VLM `{backbone}` is not in the table of known backbones (docs/MODEL.md) and vla_attc.json does not give it; write it there, e.g. {}",
                sidecar_hint(key)
            ),
        }
    })
}

fn sidecar_hint(key: &str) -> String {
    let (section, field) = key.split_once('.').unwrap_or(("vlm", key));
    format!("{{\"{section}\": {{\"{field}\": N}}}}")
}

/// Loads a SmolVLA checkpoint.
pub(super) fn load(src: &Source<'_>) -> Result<Loaded> {
    let (dir, cfg, w) = (src.dir, src.cfg, src.weights);
    let f = &cfg.smolvla;
    let backbone = f.vlm_model_name.clone().unwrap_or_default();
    let table = known_backbone(&backbone);
    let side = src.sidecar.cloned().unwrap_or_default();
    let (sv, sl, se) = (
        side.vision.unwrap_or_default(),
        side.vlm.unwrap_or_default(),
        side.expert.unwrap_or_default(),
    );

    // Vision tower: dims from the patch conv and the position table.
    let patch = w.shape(&format!("{VISION}.embeddings.patch_embedding.weight"))?;
    let [num_patches, vis_width] =
        shape2(w, &format!("{VISION}.embeddings.position_embedding.weight"))?;
    let [vis_mlp, _] = shape2(w, &format!("{VISION}.encoder.layers.0.mlp.fc1.weight"))?;
    if patch.len() != 4 || patch[0] != vis_width {
        return Err(bad(dir, format!("unexpected vision patch conv {patch:?}")));
    }
    let grid = (num_patches as f64).sqrt().round() as usize;
    if grid * grid != num_patches {
        return Err(bad(
            dir,
            format!("{num_patches} vision position embeddings do not form a square grid"),
        ));
    }
    let vis_heads = sidecar_or_table(
        sv.num_attention_heads,
        table.map(|t| t.vision_heads),
        "vision.num_attention_heads",
        &backbone,
        dir,
    )?;
    if vis_width % vis_heads != 0 {
        return Err(bad(
            dir,
            format!("vision width {vis_width} is not divisible into {vis_heads} heads"),
        ));
    }
    let vision_dims = VisionDims {
        width: vis_width,
        depth: w.count_layers(&format!("{VISION}.encoder.layers")),
        mlp: vis_mlp,
        heads: vis_heads,
        patch: patch[2],
        image_size: grid * patch[2],
        num_patches,
        layer_norm_eps: sv
            .layer_norm_eps
            .or(table.map(|t| t.vision_layer_norm_eps))
            .unwrap_or(1e-6),
    };
    let image_size = vision_dims.image_size;
    match f.resize_imgs_with_padding.as_deref() {
        Some([w_, h_]) if *w_ == image_size && *h_ == image_size => {}
        other => {
            return Err(bad(
                dir,
                format!(
                    "resize_imgs_with_padding is {other:?}; the vision tower takes {image_size}x{image_size} images, so it must be [{image_size}, {image_size}]"
                ),
            ))
        }
    }
    // Connector: pixel shuffle by the scale factor s, then Linear(D*s^2 -> width).
    let [vw, conn_in] = shape2(w, &format!("{CONNECTOR}.weight"))?;
    let s2 = conn_in / vis_width;
    let scale_factor = (s2 as f64).sqrt().round() as usize;
    if scale_factor == 0
        || scale_factor * scale_factor * vis_width != conn_in
        || grid % scale_factor != 0
    {
        return Err(bad(
            dir,
            format!(
                "the connector takes {conn_in} features: not the vision width {vis_width} times a square scale factor dividing the {grid}x{grid} grid"
            ),
        ));
    }
    for (key, given, got) in [
        ("vision.image_size", sv.image_size, image_size),
        ("vision.patch_size", sv.patch_size, patch[2]),
        ("vision.scale_factor", sv.scale_factor, scale_factor),
    ] {
        if given.is_some_and(|g| g != got) {
            return Err(bad(
                dir,
                format!("vla_attc.json says `{key}` {given:?}, the tensors say {got}"),
            ));
        }
    }

    // The VLM's text model, truncated as LeRobot did (its layer count is the keys').
    let heads = sidecar_or_table(
        sl.num_heads,
        table.map(|t| t.text_heads),
        "vlm.num_heads",
        &backbone,
        dir,
    )?;
    let kv_heads = sidecar_or_table(
        sl.num_kv_heads,
        table.map(|t| t.text_kv_heads),
        "vlm.num_kv_heads",
        &backbone,
        dir,
    )?;
    let rms_eps = sidecar_or_table(
        sl.rms_norm_eps,
        table.map(|t| t.rms_norm_eps),
        "vlm.rms_norm_eps",
        &backbone,
        dir,
    )?;
    let [q_rows, q_in] = shape2(w, &format!("{TEXT}.layers.0.self_attn.q_proj.weight"))?;
    let head_dim = sl
        .head_dim
        .or(table.map(|t| t.text_head_dim))
        .unwrap_or(q_rows / heads.max(1));
    let [vlm_mlp, _] = shape2(w, &format!("{TEXT}.layers.0.mlp.gate_proj.weight"))?;
    let [k_rows, _] = shape2(w, &format!("{TEXT}.layers.0.self_attn.k_proj.weight"))?;
    if q_in != vw
        || q_rows != heads * head_dim
        || k_rows != kv_heads * head_dim
        || heads % kv_heads != 0
    {
        return Err(bad(
            dir,
            format!(
                "the VLM's q_proj [{q_rows}, {q_in}] / k_proj [{k_rows}, ..] do not match {heads} heads and {kv_heads} KV heads of dim {head_dim} at width {vw} (check vla_attc.json)"
            ),
        ));
    }
    let vlm_depth = w.count_layers(&format!("{TEXT}.layers"));
    if f.num_vlm_layers > 0 && f.num_vlm_layers as usize != vlm_depth {
        return Err(bad(
            dir,
            format!(
                "num_vlm_layers is {} but the checkpoint holds {vlm_depth} text layers",
                f.num_vlm_layers
            ),
        ));
    }
    let vlm_dims = DecoderDims {
        width: vw,
        depth: vlm_depth,
        mlp: vlm_mlp,
        heads,
        kv_heads,
        head_dim,
    };
    let flavor = Flavor::Llama { rms_eps };
    let vlm = Decoder::load(w, TEXT, &vlm_dims, false, flavor)?;
    let [vocab_size, _] = shape2(w, &format!("{TEXT}.embed_tokens.weight"))?;
    let embed = w.get(&format!("{TEXT}.embed_tokens.weight"), &[vocab_size, vw])?;

    // The expert: LeRobot copies the text config (heads, KV heads, head dim, eps) and
    // changes only the width, the MLP size and the depth.
    let e_heads = se.num_heads.unwrap_or(heads);
    let e_kv = se.num_kv_heads.unwrap_or(kv_heads);
    let e_hd = se.head_dim.unwrap_or(head_dim);
    let e_eps = se.rms_norm_eps.unwrap_or(rms_eps);
    if (e_heads, e_kv, e_hd) != (heads, kv_heads, head_dim) {
        // LeRobot's attention uses the VLM's head counts for both stacks.
        return Err(bad(
            dir,
            "the expert's heads / KV heads / head dim must be the VLM's (LeRobot's attention uses the VLM's for both)",
        ));
    }
    let e_depth = w.count_layers(&format!("{EXPERT}.layers"));
    let [_, ew] = shape2(w, &format!("{EXPERT}.layers.0.self_attn.q_proj.weight"))?;
    let [e_mlp, _] = shape2(w, &format!("{EXPERT}.layers.0.mlp.gate_proj.weight"))?;
    if e_depth == 0 || vlm_depth % e_depth != 0 {
        return Err(bad(
            dir,
            format!(
                "the expert has {e_depth} layers, which do not divide the VLM's {vlm_depth} (LeRobot asserts this)"
            ),
        ));
    }
    if f.num_expert_layers > 0 && f.num_expert_layers as usize != e_depth {
        return Err(bad(
            dir,
            format!(
                "num_expert_layers is {} but the checkpoint holds {e_depth} expert layers",
                f.num_expert_layers
            ),
        ));
    }
    let cross_mode = f
        .attention_mode
        .as_deref()
        .unwrap_or("self_attn")
        .contains("cross");
    let every = f.self_attn_every_n_layers;
    let m = vlm_depth / e_depth;
    // LeRobot's `get_model_layers` and the path `forward` picks per VLM layer.
    let mut plan: Vec<Option<(usize, Path)>> = Vec::with_capacity(vlm_depth);
    for i in 0..vlm_depth {
        let path = if !cross_mode || (every > 0 && i as i64 % every == 0) {
            Path::SelfAttn
        } else {
            Path::Cross
        };
        if i % m == 0 {
            plan.push(Some((i / m, path)));
        } else if path == Path::Cross {
            plan.push(None);
        } else {
            // LeRobot's self-attention layer concatenates the queries of the stacks that
            // run there: with no expert layer it concatenates nothing and crashes.
            return Err(bad(
                dir,
                format!(
                    "{e_depth} expert layers under {vlm_depth} VLM layers leave self-attention layer {i} without an expert layer (attention_mode {:?}, self_attn_every_n_layers {every}): LeRobot itself crashes on this setting",
                    f.attention_mode
                ),
            ));
        }
    }
    let vkv = kv_heads * head_dim;
    let mut expert = Vec::with_capacity(e_depth);
    for j in 0..e_depth {
        let l = format!("{EXPERT}.layers.{j}");
        let path = plan
            .iter()
            .flatten()
            .find(|(jj, _)| *jj == j)
            .map(|p| p.1)
            .unwrap_or(Path::SelfAttn);
        let get = |name: &str, rows: usize, cols: usize| {
            w.get(&format!("{l}.{name}.weight"), &[rows, cols])
        };
        // A cross layer's k/v read the VLM's K/V width, a self layer's the expert's width;
        // LeRobot rebuilds them by expert index but picks the path by VLM index, so a
        // mismatch here is a checkpoint LeRobot cannot run either.
        let k_in = match path {
            Path::SelfAttn => ew,
            Path::Cross => vkv,
        };
        let k_shape = w.shape(&format!("{l}.self_attn.k_proj.weight"))?;
        if k_shape != [e_kv * e_hd, k_in] {
            return Err(bad(
                dir,
                format!(
                    "expert layer {j} runs as {} attention, so its k_proj must be [{}, {k_in}], not {k_shape:?} (attention_mode / self_attn_every_n_layers do not match the weights; LeRobot crashes on this setting too)",
                    if path == Path::Cross { "cross" } else { "self" },
                    e_kv * e_hd
                ),
            ));
        }
        let q = get("self_attn.q_proj", heads * head_dim, ew)?;
        let (k, v) = (
            get("self_attn.k_proj", e_kv * e_hd, k_in)?,
            get("self_attn.v_proj", e_kv * e_hd, k_in)?,
        );
        let (q_or_qkv, cross_kv) = match path {
            Path::SelfAttn => (Linear::new(&Tensor::cat(&[&q, &k, &v], 0)?, None)?, None),
            Path::Cross => (
                Linear::new(&q, None)?,
                Some((Linear::new(&k, None)?, Linear::new(&v, None)?)),
            ),
        };
        let (g, u) = (
            get("mlp.gate_proj", e_mlp, ew)?,
            get("mlp.up_proj", e_mlp, ew)?,
        );
        expert.push(ExpertLayer {
            in_norm: RmsNorm::load_plain(w, &format!("{l}.input_layernorm"), ew, e_eps)?,
            q_or_qkv,
            cross_kv,
            o: Linear::load(
                w,
                &format!("{l}.self_attn.o_proj"),
                heads * head_dim,
                ew,
                false,
            )?,
            post_norm: RmsNorm::load_plain(w, &format!("{l}.post_attention_layernorm"), ew, e_eps)?,
            gate_up: Linear::new(&Tensor::cat(&[&g, &u], 0)?, None)?,
            down: Linear::load(w, &format!("{l}.mlp.down_proj"), e_mlp, ew, false)?,
        });
    }

    let specials = if f.add_image_special_tokens {
        let tok = src.tokenizer.ok_or_else(|| {
            bad(
                dir,
                "add_image_special_tokens is set: the ids of <fake_token_around_image> and <global-img> come from the tokenizer, and none is loaded (give --tokenizer FILE)",
            )
        })?;
        let id = |t: &str| {
            tok.token_id(t).ok_or_else(|| {
                bad(
                    dir,
                    format!("add_image_special_tokens is set but the tokenizer has no `{t}`"),
                )
            })
        };
        let (fake, global) = (id("<fake_token_around_image>")?, id("<global-img>")?);
        if fake as usize >= vocab_size || global as usize >= vocab_size {
            return Err(bad(
                dir,
                "the image special tokens' ids are beyond the embedding table",
            ));
        }
        let rows = |ids: &[u32]| -> Result<Tensor> {
            Ok(embed.index_select(&Tensor::new(ids, &w.placement().device)?, 0)?)
        };
        Some((rows(&[fake, global])?, rows(&[fake])?))
    } else {
        None
    };
    let specials_per_image = if specials.is_some() { 3 } else { 0 };

    let (pa, ps) = (cfg.max_action_dim, cfg.max_state_dim);
    let horizon = cfg.chunk_size;
    let per_camera = num_patches / (scale_factor * scale_factor) + specials_per_image;
    let info = PolicyInfo {
        kind: PolicyKind::SmolVla,
        cameras: camera_names(cfg, dir)?,
        state_dim: cfg.state_dim(dir)?,
        action_dim: cfg.action_dim(dir)?,
        horizon,
        max_state_dim: ps,
        max_action_dim: pa,
        default_steps: f.num_steps.unwrap_or(cfg.num_inference_steps),
        image_size,
        image_pad: Pad::LeftTop,
        vocab_size,
        tokenizer_max_length: src.tokenizer_max_length,
        prefix: PrefixLayout {
            per_camera,
            per_empty_camera: specials_per_image,
            empty_cameras: f.empty_cameras,
            trailing: 1,
        },
    };
    let dev = w.placement().device.clone();
    let net = SmolVlaNet {
        vision: Siglip::load(w, VISION, &vision_dims, None)?,
        vision_dims,
        scale_factor,
        connector: Linear::load(w, CONNECTOR, conn_in, vw, false)?,
        vlm,
        embed,
        embed_scale: (vw as f64).sqrt(),
        specials,
        empty_cameras: f.empty_cameras,
        state_proj: Linear::load(w, "state_proj", ps, vw, true)?,
        action_in: Linear::load(w, "action_in_proj", pa, ew, true)?,
        action_out: Linear::load(w, "action_out_proj", ew, pa, true)?,
        mlp_in: Linear::load(w, "action_time_mlp_in", 2 * ew, ew, true)?,
        mlp_out: Linear::load(w, "action_time_mlp_out", ew, ew, true)?,
        expert,
        expert_dims: DecoderDims {
            width: ew,
            depth: e_depth,
            mlp: e_mlp,
            heads,
            kv_heads,
            head_dim,
        },
        expert_norm: RmsNorm::load_plain(w, &format!("{EXPERT}.norm"), ew, e_eps)?,
        flavor: Flavor::Llama { rms_eps: e_eps },
        plan,
        causal: block_mask(&vec![true; horizon], &dev)?,
        min_period: cfg.min_period,
        max_period: cfg.max_period,
        max_state_dim: ps,
        device: dev,
    };
    Ok(Loaded {
        net: Box::new(net),
        info,
    })
}

impl SmolVlaNet {
    /// The connector's image tokens `[C, N / s^2, width]` for `C` images (not scaled).
    fn image_tokens(&self, images: &[&[f32]]) -> Result<Tensor> {
        let x = self.vision.forward(images)?; // [C, N, D]
        let (c, n, d) = x.dims3()?;
        let (s, g) = (self.scale_factor, (n as f64).sqrt().round() as usize);
        // SmolVLM's pixel shuffle, as its connector reshapes and permutes.
        let x = x
            .reshape((c, g, g / s, d * s))?
            .permute((0, 2, 1, 3))?
            .contiguous()?
            .reshape((c, g / s, g / s, d * s * s))?
            .permute((0, 2, 1, 3))?
            .contiguous()?
            .reshape((c, n / (s * s), d * s * s))?;
        self.connector.forward(&x)
    }

    /// The prefix mask `[P, P]`: the last token (the state) is a block of its own.
    fn prefix_bias(&self, len: usize) -> Result<Tensor> {
        block_mask(
            &(0..len).map(|i| i + 1 == len).collect::<Vec<_>>(),
            &self.device,
        )
    }

    /// `x` `[B, T, Hq*hd]` -> `[B, Hq, T, hd]` with RoPE at `cos`/`sin`, pre-scaled.
    fn queries(&self, q: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
        let (b, t, _) = q.dims3()?;
        let d = &self.expert_dims;
        let q = split_heads(q, b, t, d.heads, d.head_dim)?;
        let q = apply_rope(&q, cos, sin)?;
        // hd^-1/2 is a power of two for SmolVLM's head dims (16, 64): exact.
        Ok((q * (1.0 / (d.head_dim as f64).sqrt()))?)
    }
}

/// Attention of `q` `[B, Hq, T, hd]` over each group's prefix only (no attention among the
/// suffix tokens): SmolVLA's cross-attention layers. Returns `[B, Hq, T, hd]`.
fn attend_prefix_only(q: &Tensor, prefixes: &[GroupPrefix<'_>]) -> Result<Tensor> {
    let (b, hq, t, hd) = q.dims4()?;
    let hkv = prefixes[0].k.dim(0)?;
    let g = hq / hkv;
    let mut outs = Vec::with_capacity(hkv);
    for j in 0..hkv {
        let qj = q.narrow(1, j * g, g)?.reshape((b, g * t, hd))?;
        let mut parts = Vec::with_capacity(prefixes.len());
        let mut first = 0;
        for p in prefixes {
            let qg = qj.narrow(0, first, p.rows)?;
            first += p.rows;
            let (kp, vp) = (p.k.get(j)?, p.v.get(j)?);
            let rows = qg.reshape((p.rows * g * t, hd))?;
            let scores = rows.matmul(&kp.t()?)?.to_dtype(DType::F32)?;
            let probs = softmax(&scores)?.to_dtype(vp.dtype())?;
            parts.push(probs.matmul(&vp)?.reshape((p.rows, g * t, hd))?);
        }
        let out = if parts.len() == 1 {
            parts.pop().expect("one group")
        } else {
            Tensor::cat(&parts, 0)?
        };
        outs.push(out.reshape((b, g, t, hd))?);
    }
    Ok(if hkv == 1 {
        outs.pop().expect("one head group")
    } else {
        Tensor::cat(&outs, 1)?
    })
}

impl Network for SmolVlaNet {
    fn vlm_dims(&self) -> &DecoderDims {
        &self.vlm.dims
    }

    /// Per present camera (config order) `[specials] image tokens * sqrt(width) [special]`,
    /// then the special tokens of up to `empty_cameras` absent ones, the prompt's
    /// embeddings * sqrt(width), and the state token `state_proj(state)` (unscaled).
    fn embed_prefix_batch(&self, obs: &[&PreparedObservation]) -> Result<Vec<Tensor>> {
        let present = present_images(obs);
        let per = self.vision_dims.num_patches / (self.scale_factor * self.scale_factor);
        let img = if present.is_empty() {
            None
        } else {
            let t = self.image_tokens(&present)?;
            let (c, n, w) = t.dims3()?;
            Some((t.reshape((c * n, w))? * self.embed_scale)?)
        };
        let lang = prompt_embeddings(&self.embed, self.embed_scale, obs)?;
        let states: Vec<Tensor> = obs
            .iter()
            .map(|o| padded_state(o, self.max_state_dim, &self.device))
            .collect::<Result<_>>()?;
        let states = self.state_proj.forward(&Tensor::stack(&states, 0)?)?; // [B, width]
        let dtype = self.embed.dtype();
        let (mut first_img, mut first_tok) = (0, 0);
        let mut out = Vec::with_capacity(obs.len());
        for (i, o) in obs.iter().enumerate() {
            let cams = o.images.iter().flatten().count();
            let empties = (o.images.len() - cams).min(self.empty_cameras);
            let mut parts: Vec<Tensor> = Vec::new();
            for c in 0..cams {
                let img_c = part(&img, (first_img + c) * per, per)?.expect("image tokens");
                match &self.specials {
                    Some((start, end)) => {
                        parts.extend([start.clone(), img_c.to_dtype(dtype)?, end.clone()])
                    }
                    None => parts.push(img_c.to_dtype(dtype)?),
                }
            }
            if let Some((start, end)) = &self.specials {
                for _ in 0..empties {
                    parts.extend([start.clone(), end.clone()]);
                }
            }
            if let Some(lang) = part(&lang, first_tok, o.tokens.len())? {
                parts.push(lang);
            }
            parts.push(states.get(i)?.unsqueeze(0)?.to_dtype(dtype)?);
            first_img += cams;
            first_tok += o.tokens.len();
            out.push(Tensor::cat(&parts, 0)?);
        }
        Ok(out)
    }

    fn prefill_batch(
        &self,
        obs: &[&PreparedObservation],
        keep_hidden: bool,
    ) -> Result<Vec<PrefixContext>> {
        let xs = self.embed_prefix_batch(obs)?;
        let biases: Vec<Tensor> = xs
            .iter()
            .map(|x| self.prefix_bias(x.dim(0)?))
            .collect::<Result<_>>()?;
        let refs: Vec<&Tensor> = xs.iter().collect();
        let done = self.vlm.prefill_batch(&refs, &biases, keep_hidden)?;
        let d = &self.vlm.dims;
        obs.iter()
            .zip(done)
            .map(|(o, (cache, hidden))| {
                // The cross layers' keys and values: the expert's projection of the VLM's
                // post-RoPE K/V flattened over KV heads ([P, kv*hd]), computed once here
                // instead of at every Euler step.
                let p = cache.len;
                let flat = |t: &Tensor| -> Result<Tensor> {
                    Ok(t.transpose(0, 1)?
                        .contiguous()?
                        .reshape((p, d.kv_heads * d.head_dim))?)
                };
                let heads = |t: Tensor| -> Result<Tensor> {
                    Ok(t.reshape((p, d.kv_heads, d.head_dim))?
                        .transpose(0, 1)?
                        .contiguous()?)
                };
                let expert_kv = self
                    .plan
                    .iter()
                    .zip(&cache.layers)
                    .map(|(step, (k, v))| match step {
                        Some((j, Path::Cross)) => {
                            let (kp, vp) = self.expert[*j]
                                .cross_kv
                                .as_ref()
                                .expect("cross layers have their projections");
                            Ok(Some((
                                heads(kp.forward(&flat(k)?)?)?,
                                heads(vp.forward(&flat(v)?)?)?,
                            )))
                        }
                        _ => Ok(None),
                    })
                    .collect::<Result<_>>()?;
                Ok(PrefixContext {
                    cache,
                    state: padded_state(o, self.max_state_dim, &self.device)?,
                    hidden,
                    expert_kv,
                })
            })
            .collect()
    }

    fn vlm_block_hidden(&self, ctx: &PrefixContext, tokens: &Tensor) -> Result<Vec<Tensor>> {
        decoder_block_hidden(&self.vlm, ctx, tokens)
    }

    fn velocity_groups(&self, groups: &[(&PrefixContext, &Tensor, f32)]) -> Result<Vec<Tensor>> {
        let (_, h, _) = groups[0].1.dims3()?;
        let (rows, r, x) = group_rows(groups)?;
        let ew = self.expert_dims.width;
        let temb = time_embeddings(groups, ew, self.min_period, self.max_period, &self.device)?;
        let temb = temb
            .index_select(&row_groups(&rows, &self.device)?, 0)?
            .unsqueeze(1)?
            .broadcast_as((r, h, ew))?;
        let actions = self.action_in.forward(&x)?;
        let at = Tensor::cat(&[&actions, &temb.to_dtype(actions.dtype())?], 2)?;
        let mut hs = self
            .mlp_out
            .forward(&candle_nn::ops::silu(&self.mlp_in.forward(&at)?)?)?;

        let d = &self.expert_dims;
        let dtype = self.expert[0].q_or_qkv.dtype();
        // Self layers: positions n_prefix + 0..H per group; cross layers: 0..H for all.
        let starts: Vec<(usize, usize)> = groups
            .iter()
            .zip(&rows)
            .map(|(g, &n)| (g.0.cache.len, n))
            .collect();
        let flavor = self.flavor;
        let (cos_s, sin_s) = flavor.rope_for_groups(&starts, h, d.head_dim, &self.device, dtype)?;
        let (cos_c, sin_c) = flavor.rope_tables(0, h, d.head_dim, &self.device, dtype)?;
        for (i, step) in self.plan.iter().enumerate() {
            let Some((j, path)) = step else { continue };
            let l = &self.expert[*j];
            let y = l.in_norm.forward(&hs)?;
            let proj = l.q_or_qkv.forward(&y)?;
            let qw = d.heads * d.head_dim;
            let att = match path {
                Path::SelfAttn => {
                    let kw = d.kv_heads * d.head_dim;
                    let q = self.queries(&proj.narrow(2, 0, qw)?, &cos_s, &sin_s)?;
                    let k = split_heads(&proj.narrow(2, qw, kw)?, r, h, d.kv_heads, d.head_dim)?;
                    let k = apply_rope(&k, &cos_s, &sin_s)?;
                    let v =
                        split_heads(&proj.narrow(2, qw + kw, kw)?, r, h, d.kv_heads, d.head_dim)?;
                    let prefixes: Vec<GroupPrefix<'_>> = groups
                        .iter()
                        .zip(&rows)
                        .map(|(g, &n)| {
                            let (k, v) = &g.0.cache.layers[i];
                            GroupPrefix { k, v, rows: n }
                        })
                        .collect();
                    attend(&q, &k, &v, &prefixes, Some(&self.causal))?
                }
                Path::Cross => {
                    let q = self.queries(&proj, &cos_c, &sin_c)?;
                    let prefixes: Vec<GroupPrefix<'_>> = groups
                        .iter()
                        .zip(&rows)
                        .map(|(g, &n)| {
                            let (k, v) = g.0.expert_kv[i]
                                .as_ref()
                                .expect("prefilled by this network: cross K/V present");
                            GroupPrefix { k, v, rows: n }
                        })
                        .collect();
                    attend_prefix_only(&q, &prefixes)?
                }
            };
            let att = att.transpose(1, 2)?.contiguous()?.reshape((r, h, qw))?;
            let hs1 = (&hs.to_dtype(dtype)? + l.o.forward(&att)?)?;
            let m = l.post_norm.forward(&hs1)?;
            let m = l.down.forward(&flavor.gated(&l.gate_up.forward(&m)?)?)?;
            hs = (hs1 + m)?;
        }
        let out = self.expert_norm.forward(&hs)?;
        let v = self.action_out.forward(&out.contiguous()?)?;
        split_rows(v, &rows)
    }
}
