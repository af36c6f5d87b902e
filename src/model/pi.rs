//! The PI family (PI0, PI0.5): SigLIP + PaliGemma's projector, a Gemma VLM and a Gemma
//! action expert attending jointly to the prefix and its own suffix (PI0: a state token and
//! the time embedding concatenated to the actions; PI0.5: adaRMS time conditioning).

use candle_core::{Device, Tensor};

use super::config::{ArchConfig, DecoderDims};
use super::decoder::{Decoder, Flavor, StepModulation, SuffixGroup};
use super::family::{
    decoder_block_hidden, group_rows, padded_state, part, present_images, prompt_embeddings,
    row_groups, split_rows, time_embeddings, Loaded, Network, Source,
};
use super::image::Pad;
use super::keys;
use super::layers::Linear;
use super::prefix::{block_mask, PrefixContext};
use super::siglip::Siglip;
use super::{ModelError, PolicyInfo, PolicyKind, PrefixLayout, PreparedObservation, Result};

enum Head {
    Pi0 {
        state_proj: Linear,
        mlp_in: Linear,
        mlp_out: Linear,
        /// The suffix mask: the state token (its own block) cannot see the actions.
        suffix_bias: Tensor,
    },
    Pi05 {
        time_in: Linear,
        time_out: Linear,
    },
}

/// A PI0 / PI0.5 network.
pub(super) struct PiNet {
    arch: ArchConfig,
    siglip: Siglip,
    vlm: Decoder,
    expert: Decoder,
    embed: Tensor,
    embed_scale: f64,
    action_in: Linear,
    action_out: Linear,
    head: Head,
    max_state_dim: usize,
    device: Device,
}

/// Loads a PI0 / PI0.5 checkpoint.
pub(super) fn load(src: &Source<'_>) -> Result<Loaded> {
    let (dir, cfg, w) = (src.dir, src.cfg, src.weights);
    let arch = ArchConfig::infer(cfg, src.sidecar, w, dir)?;
    let kind = arch.kind;
    let image_size = cfg
        .image_resolution
        .as_ref()
        .and_then(|r| r.first().copied())
        .unwrap_or(arch.vision.image_size);
    if image_size != arch.vision.image_size {
        return Err(ModelError::Checkpoint {
            path: dir.join("config.json"),
            msg: format!(
                "image_resolution {image_size} does not match the SigLIP position grid ({} px)",
                arch.vision.image_size
            ),
        });
    }
    let (vw, ew) = (arch.vlm.width, arch.expert.width);
    let siglip = Siglip::load(w, keys::VISION, &arch.vision, Some((keys::PROJECTOR, vw)))?;
    let vlm = Decoder::load(w, keys::VLM, &arch.vlm, false, Flavor::Gemma)?;
    let expert = Decoder::load(
        w,
        keys::EXPERT,
        &arch.expert,
        kind == PolicyKind::Pi05,
        Flavor::Gemma,
    )?;
    let embed = w.get(
        &format!("{}.embed_tokens.weight", keys::VLM),
        &[arch.vocab_size, vw],
    )?;
    let (pa, ps) = (arch.max_action_dim, arch.max_state_dim);
    let action_in = Linear::load(w, "action_in_proj", pa, ew, true)?;
    let action_out = Linear::load(w, "action_out_proj", ew, pa, true)?;
    let head = match kind {
        PolicyKind::Pi0 => Head::Pi0 {
            state_proj: Linear::load(w, "state_proj", ps, ew, true)?,
            mlp_in: Linear::load(w, "action_time_mlp_in", 2 * ew, ew, true)?,
            mlp_out: Linear::load(w, "action_time_mlp_out", ew, ew, true)?,
            // ar = [1, 1, 0, ...]: the state token, then the action block.
            suffix_bias: block_mask(
                &(0..=arch.horizon).map(|i| i < 2).collect::<Vec<_>>(),
                &w.placement().device,
            )?,
        },
        _ => Head::Pi05 {
            time_in: Linear::load(w, "time_mlp_in", ew, ew, true)?,
            time_out: Linear::load(w, "time_mlp_out", ew, ew, true)?,
        },
    };
    let info = PolicyInfo {
        kind,
        cameras: super::family::camera_names(cfg, dir)?,
        state_dim: cfg.state_dim(dir)?,
        action_dim: cfg.action_dim(dir)?,
        horizon: arch.horizon,
        max_state_dim: ps,
        max_action_dim: pa,
        default_steps: cfg.num_inference_steps,
        image_size,
        image_pad: Pad::Centre,
        vocab_size: arch.vocab_size,
        tokenizer_max_length: src.tokenizer_max_length,
        prefix: PrefixLayout {
            per_camera: arch.vision.num_patches,
            per_empty_camera: 0,
            empty_cameras: 0,
            trailing: 0,
        },
    };
    let net = PiNet {
        embed_scale: (vw as f64).sqrt(),
        max_state_dim: ps,
        device: w.placement().device.clone(),
        arch,
        siglip,
        vlm,
        expert,
        embed,
        action_in,
        action_out,
        head,
    };
    Ok(Loaded {
        net: Box::new(net),
        info,
    })
}

impl Network for PiNet {
    fn vlm_dims(&self) -> &DecoderDims {
        &self.arch.vlm
    }

    /// Image tokens of each present camera in config order (not scaled), then the
    /// language embeddings scaled by sqrt(width).
    fn embed_prefix_batch(&self, obs: &[&PreparedObservation]) -> Result<Vec<Tensor>> {
        let present = present_images(obs);
        let w = self.arch.vlm.width;
        let np = self.arch.vision.num_patches;
        let img = if present.is_empty() {
            None
        } else {
            let img = self.siglip.forward(&present)?;
            Some(img.reshape((present.len() * np, w))?)
        };
        let lang = prompt_embeddings(&self.embed, self.embed_scale, obs)?;
        let (mut first_img, mut first_tok) = (0, 0);
        let mut out = Vec::with_capacity(obs.len());
        for o in obs {
            let cams = o.images.iter().flatten().count();
            let img_o = part(&img, first_img * np, cams * np)?;
            let lang_o = part(&lang, first_tok, o.tokens.len())?;
            first_img += cams;
            first_tok += o.tokens.len();
            out.push(match (img_o, lang_o) {
                (Some(img), Some(lang)) => Tensor::cat(&[&img.to_dtype(lang.dtype())?, &lang], 0)?,
                (Some(img), None) => img,
                (None, Some(lang)) => lang,
                (None, None) => {
                    return Err(ModelError::invalid(
                        "observation",
                        "nothing to prefill: no image and no token",
                    ))
                }
            });
        }
        Ok(out)
    }

    fn prefill_batch(
        &self,
        obs: &[&PreparedObservation],
        keep_hidden: bool,
    ) -> Result<Vec<PrefixContext>> {
        let xs = self.embed_prefix_batch(obs)?;
        let refs: Vec<&Tensor> = xs.iter().collect();
        let done = self.vlm.prefill_batch(&refs, &[], keep_hidden)?;
        obs.iter()
            .zip(done)
            .map(|(o, (cache, hidden))| {
                Ok(PrefixContext {
                    cache,
                    state: padded_state(o, self.max_state_dim, &self.device)?,
                    hidden,
                    expert_kv: Vec::new(),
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
        let ew = self.arch.expert.width;
        let (lo, hi) = (self.arch.min_period, self.arch.max_period);
        let temb = time_embeddings(groups, ew, lo, hi, &self.device)?; // [G, ew]
        let actions = self.action_in.forward(&x)?;
        let suffix_groups: Vec<SuffixGroup<'_>> = groups
            .iter()
            .zip(&rows)
            .map(|((ctx, _, _), &n)| SuffixGroup {
                cache: &ctx.cache,
                start: ctx.cache.len,
                rows: n,
            })
            .collect();
        let out = match &self.head {
            Head::Pi0 {
                state_proj,
                mlp_in,
                mlp_out,
                suffix_bias,
            } => {
                // Each row's group, to give it its group's time embedding and state token.
                let of_row = row_groups(&rows, &self.device)?;
                let temb = temb
                    .index_select(&of_row, 0)?
                    .unsqueeze(1)?
                    .broadcast_as((r, h, ew))?;
                let at = Tensor::cat(&[&actions, &temb], 2)?;
                let at = mlp_out.forward(&candle_nn::ops::silu(&mlp_in.forward(&at)?)?)?;
                let states: Vec<&Tensor> = groups.iter().map(|g| &g.0.state).collect();
                let state = state_proj.forward(&Tensor::stack(&states, 0)?)?; // [G, ew]
                let state = state.index_select(&of_row, 0)?.unsqueeze(1)?;
                let suffix = Tensor::cat(&[&state, &at], 1)?;
                let y = self.expert.forward_suffix_groups(
                    &suffix,
                    &suffix_groups,
                    Some(suffix_bias),
                    None,
                )?;
                y.narrow(1, 1, h)?
            }
            Head::Pi05 { time_in, time_out } => {
                let cond = candle_nn::ops::silu(&time_in.forward(&temb)?)?;
                let cond = candle_nn::ops::silu(&time_out.forward(&cond)?)?;
                let mods = self.expert.modulation_groups(&cond)?;
                let mods: Vec<&StepModulation> = mods.iter().collect();
                // ar = [1, 0, 0, ...]: the 50 action tokens attend to each other freely.
                self.expert
                    .forward_suffix_groups(&actions, &suffix_groups, None, Some(&mods))?
            }
        };
        let v = self.action_out.forward(&out.contiguous()?)?;
        split_rows(v, &rows)
    }
}
