//! The SigLIP vision tower (PaliGemma's, and SmolVLM's, which is the same network under
//! other keys), optionally followed by PaliGemma's multi-modal projector: images
//! `[C, 3, S, S]` in `[-1, 1]` -> `[C, num_patches, width]` (the projector's width, else
//! the tower's after its post-LayerNorm).

use candle_core::Tensor;

use super::config::VisionDims;
use super::layers::{gelu_tanh, merge_heads, softmax, split_heads, LayerNorm, Linear};
use super::weights::Weights;
use super::Result;

struct Block {
    ln1: LayerNorm,
    /// q, k and v stacked into one matmul.
    qkv: Linear,
    o: Linear,
    ln2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

/// The vision tower and projector.
pub struct Siglip {
    dims: VisionDims,
    patch: Linear,
    pos: Tensor,
    blocks: Vec<Block>,
    post_ln: LayerNorm,
    projector: Option<Linear>,
}

impl Siglip {
    /// The tower under `p` (`…vision_model`) and, if given, a projector `(key, width)`.
    pub fn load(
        w: &Weights,
        p: &str,
        dims: &VisionDims,
        projector: Option<(&str, usize)>,
    ) -> Result<Self> {
        let d = dims.width;
        let eps = dims.layer_norm_eps;
        let pk = format!("{p}.embeddings.patch_embedding");
        let conv = w.get(&format!("{pk}.weight"), &[d, 3, dims.patch, dims.patch])?;
        let bias = w.get(&format!("{pk}.bias"), &[d])?;
        let patch = Linear::new(&conv.reshape((d, 3 * dims.patch * dims.patch))?, Some(bias))?;
        let pos = w.get(
            &format!("{p}.embeddings.position_embedding.weight"),
            &[dims.num_patches, d],
        )?;
        let mut blocks = Vec::with_capacity(dims.depth);
        for i in 0..dims.depth {
            let b = format!("{p}.encoder.layers.{i}");
            blocks.push(Block {
                ln1: LayerNorm::load(w, &format!("{b}.layer_norm1"), d, eps)?,
                qkv: {
                    let part = |n: &str| -> Result<(Tensor, Tensor)> {
                        Ok((
                            w.get(&format!("{b}.self_attn.{n}.weight"), &[d, d])?,
                            w.get(&format!("{b}.self_attn.{n}.bias"), &[d])?,
                        ))
                    };
                    let (q, k, v) = (part("q_proj")?, part("k_proj")?, part("v_proj")?);
                    Linear::new(
                        &Tensor::cat(&[&q.0, &k.0, &v.0], 0)?,
                        Some(Tensor::cat(&[&q.1, &k.1, &v.1], 0)?),
                    )?
                },
                o: Linear::load(w, &format!("{b}.self_attn.out_proj"), d, d, true)?,
                ln2: LayerNorm::load(w, &format!("{b}.layer_norm2"), d, eps)?,
                fc1: Linear::load(w, &format!("{b}.mlp.fc1"), d, dims.mlp, true)?,
                fc2: Linear::load(w, &format!("{b}.mlp.fc2"), dims.mlp, d, true)?,
            });
        }
        Ok(Siglip {
            dims: dims.clone(),
            patch,
            pos,
            blocks,
            post_ln: LayerNorm::load(w, &format!("{p}.post_layernorm"), d, eps)?,
            projector: projector
                .map(|(key, width)| Linear::load(w, key, d, width, true))
                .transpose()?,
        })
    }

    /// Cuts `[3, S, S]` images into patch rows `[C * num_patches, 3 * p * p]` in the order
    /// of the conv weight (channel, row, column), so the patch conv is one matmul.
    fn patchify(&self, images: &[&[f32]]) -> Result<Tensor> {
        let (s, p) = (self.dims.image_size, self.dims.patch);
        let g = s / p;
        let row = 3 * p * p;
        let mut out = vec![0f32; images.len() * g * g * row];
        for (ci, img) in images.iter().enumerate() {
            for py in 0..g {
                for px in 0..g {
                    let base = ((ci * g + py) * g + px) * row;
                    for c in 0..3 {
                        for ky in 0..p {
                            let src = c * s * s + (py * p + ky) * s + px * p;
                            let dst = base + (c * p + ky) * p;
                            out[dst..dst + p].copy_from_slice(&img[src..src + p]);
                        }
                    }
                }
            }
        }
        Ok(Tensor::from_vec(
            out,
            (images.len() * g * g, row),
            self.pos.device(),
        )?)
    }

    /// `[C, num_patches, width]` for `C` images (each `3*S*S`, CHW, [-1,1]).
    pub fn forward(&self, images: &[&[f32]]) -> Result<Tensor> {
        let c = images.len();
        let (t, d, h) = (self.dims.num_patches, self.dims.width, self.dims.heads);
        let hd = d / h;
        let scale = 1.0 / (hd as f64).sqrt();
        let x = self
            .patch
            .forward(&self.patchify(images)?)?
            .reshape((c, t, d))?;
        let mut x = x.broadcast_add(&self.pos)?;
        for b in &self.blocks {
            let y = b.ln1.forward(&x)?;
            let qkv = b.qkv.forward(&y)?;
            let q = split_heads(&qkv.narrow(2, 0, d)?, c, t, h, hd)?;
            let k = split_heads(&qkv.narrow(2, d, d)?, c, t, h, hd)?;
            let v = split_heads(&qkv.narrow(2, 2 * d, d)?, c, t, h, hd)?;
            // One image at a time: all images' `[heads, t, t]` scores at once, alive twice
            // over (scaled, softmaxed), were the peak of a full SmolVLA prefill (3 x 12 x
            // 1024^2 f32 = 151 MB each). Per image the operations are the same ones.
            let attend = |i: usize| -> Result<Tensor> {
                let (q, k, v) = (q.narrow(0, i, 1)?, k.narrow(0, i, 1)?, v.narrow(0, i, 1)?);
                let att = (q.matmul(&k.t()?)? * scale)?;
                Ok(softmax(&att)?.matmul(&v)?)
            };
            // (`cat` of one tensor is that tensor: no copy for a single camera.)
            let att = Tensor::cat(&(0..c).map(attend).collect::<Result<Vec<_>>>()?, 0)?;
            let o = b.o.forward(&merge_heads(&att)?)?.reshape((c, t, d))?;
            x = (x + o)?;
            let y = b.ln2.forward(&x)?;
            let y = b.fc2.forward(&gelu_tanh(&b.fc1.forward(&y)?)?)?;
            x = (x + y)?;
        }
        let x = self.post_ln.forward(&x)?;
        match &self.projector {
            Some(p) => p.forward(&x),
            None => Ok(x),
        }
    }
}
