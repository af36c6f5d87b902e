//! Camera-image preprocessing, exactly as LeRobot 0.6.1 / openpi do it for PI0 / PI0.5.
//!
//! This module owns the path from a client's pixels to the tensor layout SigLIP takes:
//! [`decode`] (raw RGB8, borrowed, or a JPEG / PNG file -> [`Rgb8Image`]: the one full-size
//! copy), [`resize_with_pad`] (reads the bytes as `k / 255`; aspect-preserving resize with torch's bilinear
//! `align_corners=False`, no antialias, arithmetic in `f32` like torch's CPU kernel, then
//! clamp to `[0, 1]` and centred zero padding) and [`to_chw_signed`] (HWC -> CHW and
//! `x * 2 - 1`). Nothing here panics on client input: bad input is a
//! [`ModelError::InvalidInput`] that names the request field.
//!
//! Parity with torch is pinned by `tests/image.rs` against a fixture made with real torch
//! (`tests/fixtures/resize/make_resize_fixture.py`).

use std::borrow::Cow;

use crate::model::kernels::multiversion;
use crate::model::{ModelError, Pixels, Result};

/// A decoded camera image: HWC row-major RGB8, borrowed from the request when it sent raw
/// `rgb8`, else the decoder's own buffer. This is the only full-size copy of an image the
/// server makes: [`resize_with_pad`] reads these bytes and writes the model-sized floats
/// (a 4096x2048 image is 25 MB here; as floats it would be 100 MB more).
#[derive(Debug, Clone, PartialEq)]
pub struct Rgb8Image<'a> {
    pub height: usize,
    pub width: usize,
    /// `height * width * 3` bytes, pixel `(y, x)` channel `c` at `(y * width + x) * 3 + c`.
    pub data: Cow<'a, [u8]>,
}

impl Rgb8Image<'_> {
    /// As `[0, 1]` floats (`k / 255`), the values [`resize_with_pad`] reads.
    pub fn to_f32(&self) -> ImageF32 {
        ImageF32 {
            height: self.height,
            width: self.width,
            data: self.data.iter().map(|&k| unit_u8(k)).collect(),
        }
    }
}

/// A resized image: HWC row-major RGB, `f32` values in `[0, 1]`.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageF32 {
    pub height: usize,
    pub width: usize,
    /// `height * width * 3` values, pixel `(y, x)` channel `c` at `(y * width + x) * 3 + c`.
    pub data: Vec<f32>,
}

/// Number of channels of every image here (RGB).
const CHANNELS: usize = 3;

/// `k / 255` as torch's `tensor.float() / 255` computes it.
#[inline]
fn unit_u8(k: u8) -> f32 {
    k as f32 / 255.0
}

/// Decodes one client image into RGB8 (no copy of raw `rgb8`).
///
/// `Pixels::Rgb8` must have both sides `>= 1` and exactly `height * width * 3` bytes;
/// `Pixels::Encoded` must be a PNG or JPEG file (any colour type; it is converted to RGB8,
/// alpha dropped; an 8-bit RGB file is used as decoded). `field` names the request field in
/// the error (e.g. `observation.images[0].rgb8`).
pub fn decode<'a>(pixels: &'a Pixels, field: &str) -> Result<Rgb8Image<'a>> {
    match pixels {
        Pixels::Rgb8 {
            height,
            width,
            data,
        } => {
            let (h, w) = (*height as usize, *width as usize);
            if h == 0 || w == 0 {
                return Err(ModelError::invalid(
                    field,
                    format!("height and width must be >= 1, got {h}x{w}"),
                ));
            }
            let expected = h.checked_mul(w).and_then(|n| n.checked_mul(CHANNELS));
            match expected {
                Some(n) if n == data.len() => Ok(Rgb8Image {
                    height: h,
                    width: w,
                    data: Cow::Borrowed(data),
                }),
                Some(n) => Err(ModelError::invalid(
                    field,
                    format!("expected {n} bytes ({h}x{w}x3), got {}", data.len()),
                )),
                None => Err(ModelError::invalid(
                    field,
                    format!("{h}x{w}x3 bytes overflows usize, got {}", data.len()),
                )),
            }
        }
        Pixels::Encoded(bytes) => {
            if bytes.is_empty() {
                return Err(ModelError::invalid(
                    field,
                    "cannot decode as PNG or JPEG: empty input",
                ));
            }
            let format = image::guess_format(bytes).map_err(|e| {
                ModelError::invalid(field, format!("cannot decode as PNG or JPEG: {e}"))
            })?;
            if !matches!(format, image::ImageFormat::Png | image::ImageFormat::Jpeg) {
                return Err(ModelError::invalid(
                    field,
                    format!("cannot decode as PNG or JPEG: looks like {format:?}"),
                ));
            }
            // `load_from_memory_with_format` applies the crate's default memory limits, so a
            // file that claims enormous dimensions is an error, not an allocation failure.
            let img = image::load_from_memory_with_format(bytes, format).map_err(|e| {
                ModelError::invalid(field, format!("cannot decode as PNG or JPEG: {e}"))
            })?;
            // Moves the decoder's buffer when it is RGB8 already; converts otherwise.
            let rgb = img.into_rgb8();
            let (w, h) = (rgb.width() as usize, rgb.height() as usize);
            if h == 0 || w == 0 {
                return Err(ModelError::invalid(
                    field,
                    format!("decoded image is empty ({h}x{w})"),
                ));
            }
            Ok(Rgb8Image {
                height: h,
                width: w,
                data: Cow::Owned(rgb.into_raw()),
            })
        }
    }
}

/// One output coordinate of a 1-D linear resize: the two source indices and their weights.
#[derive(Debug, Clone, Copy)]
struct Tap {
    i0: usize,
    i1: usize,
    w0: f32,
    w1: f32,
}

/// Source taps for resizing `in_size` samples to `out_size`, as torch's CPU
/// `upsample_bilinear2d` computes them with `align_corners=False` and no explicit scale:
/// `scale = in / out` (f32), `src = scale * (dst + 0.5) - 0.5` clamped at 0,
/// `i0 = min(floor(src), in - 1)`, `i1 = i0 + 1` unless `i0` is the last sample,
/// `w1 = clamp(src - i0, 0, 1)`, `w0 = 1 - w1`. Equal sizes copy (`w0 = 1`, `w1 = 0`).
fn taps(in_size: usize, out_size: usize) -> Vec<Tap> {
    if in_size == out_size {
        return (0..out_size)
            .map(|i| Tap {
                i0: i,
                i1: i,
                w0: 1.0,
                w1: 0.0,
            })
            .collect();
    }
    let scale = in_size as f32 / out_size as f32;
    (0..out_size)
        .map(|dst| {
            let src = source_index(scale, dst);
            let i0 = (src.floor() as usize).min(in_size - 1);
            let i1 = if i0 < in_size - 1 { i0 + 1 } else { i0 };
            let w1 = (src - i0 as f32).clamp(0.0, 1.0);
            Tap {
                i0,
                i1,
                w0: 1.0 - w1,
                w1,
            }
        })
        .collect()
}

/// `scale * (dst + 0.5) - 0.5` in f32, clamped at 0 (torch's
/// `area_pixel_compute_source_index` for linear modes, `align_corners=False`).
///
/// A separate multiply and subtract, not a fused multiply-add: that is what torch's generic
/// CPU kernel does (the one it runs with more than one intra-op thread and output
/// height + width > 128, always the case for 224x224). Its single-thread channels-last kernel
/// fuses this expression instead, which moves a weight by one ulp of the source index where
/// `scale * (dst + 0.5)` crosses a power of two (differences of a few 1e-6 at most).
#[inline]
fn source_index(scale: f32, dst: usize) -> f32 {
    let src = scale * (dst as f32 + 0.5) - 0.5;
    if src < 0.0 {
        0.0
    } else {
        src
    }
}

/// `a * w0 + b * w1` rounded as torch's x86-64 CPU build computes `t0 * w0 + t1 * w1` in its
/// generic kernel: the compiler contracts it to `fma(a, w0, b * w1)`. This is bit-exact with
/// torch 2.15 (AVX2 / AVX512 dispatch); the plain two-product form differs by up to 1 ulp.
#[inline(always)]
fn lerp(a: f32, b: f32, w0: f32, w1: f32) -> f32 {
    a.mul_add(w0, b * w1)
}

/// Resizes `img` without distortion to fit `out_h x out_w` and zero-pads it, centred.
///
/// As LeRobot's `resize_with_pad_torch`: `ratio = max(w / out_w, h / out_h)` (f64),
/// `rh = int(h / ratio)`, `rw = int(w / ratio)`; a bilinear resize to `rh x rw`
/// (torch `F.interpolate(mode="bilinear", align_corners=False)`, no antialias, f32
/// arithmetic in the order of torch's CPU kernel); clamp to `[0, 1]`; then zero padding with
/// `(out_h - rh) / 2` rows on top (the rest at the bottom) and likewise left / right.
/// An image already `out_h x out_w` is returned as floats unchanged, as LeRobot skips the
/// resize then.
pub fn resize_with_pad(img: &Rgb8Image<'_>, out_h: usize, out_w: usize) -> ImageF32 {
    resize_with_pad_at(img, out_h, out_w, Pad::Centre)
}

/// Where [`resize_with_pad_at`] puts the padding.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pad {
    /// PI0 / PI0.5 (`resize_with_pad_torch`): half on each side, the odd row / column at
    /// the bottom / right.
    Centre,
    /// SmolVLA (`modeling_smolvla.resize_with_pad`): all of it on the left and the top.
    LeftTop,
}

/// [`resize_with_pad`] with the padding placed as `pad` says; the resize itself is the same
/// rule for both (SmolVLA's `int()` truncation and bilinear interpolation are PI0's).
pub fn resize_with_pad_at(img: &Rgb8Image<'_>, out_h: usize, out_w: usize, pad: Pad) -> ImageF32 {
    let (h, w) = (img.height, img.width);
    let src: &[u8] = &img.data;
    if h == out_h && w == out_w {
        return img.to_f32();
    }
    if h == 0 || w == 0 || out_h == 0 || out_w == 0 {
        // Nothing to sample from (or into): an all-padding image.
        return ImageF32 {
            height: out_h,
            width: out_w,
            data: vec![0.0; out_h * out_w * CHANNELS],
        };
    }
    let ratio = f64::max(w as f64 / out_w as f64, h as f64 / out_h as f64);
    // Python's int() truncates toward zero; the quotients are positive. The result is at
    // most the target side, but guard against it and against 0 for extreme aspect ratios
    // (torch would reject an empty output; we keep one row / column instead of panicking).
    let rh = ((h as f64 / ratio) as usize).clamp(1, out_h);
    let rw = ((w as f64 / ratio) as usize).clamp(1, out_w);
    let (pad_top, pad_left) = match pad {
        Pad::Centre => ((out_h - rh) / 2, (out_w - rw) / 2),
        Pad::LeftTop => (out_h - rh, out_w - rw),
    };

    let ty = taps(h, rh);
    let tx = taps(w, rw);
    let mut data = vec![0.0f32; out_h * out_w * CHANNELS];
    let at = Placed {
        top: pad_top,
        left: pad_left,
        out_w,
    };
    bilinear(src, w, &ty, &tx, at, &mut data);
    ImageF32 {
        height: out_h,
        width: out_w,
        data,
    }
}

/// Where the resized image goes in the padded output: its top-left corner and the output's
/// width.
#[derive(Clone, Copy)]
struct Placed {
    top: usize,
    left: usize,
    out_w: usize,
}

// The bilinear loop of [`resize_with_pad_at`], compiled for the CPU's vector width with
// FMA where it has it. A baseline x86-64 build has no FMA instruction, so the `f32::mul_add`
// that [`lerp`] needs for torch's rounding is a call to libm's `fmaf` per multiply-add: a
// 32x32 -> 224x224 resize took 1.6 ms on the front end's threads, 0.56 ms with FMA
// (`cargo bench --bench model -- preprocess`, two cameras: 2.6-3.1 ms -> 1.1-1.5 ms). A
// fused multiply-add is exactly rounded either way, so every variant gives the same bits.
multiversion!(bilinear => bilinear_rows(
    src: &[u8], w: usize, ty: &[Tap], tx: &[Tap], at: Placed, data: &mut [f32]
));

/// The loop itself, inlined into each of `bilinear`'s variants.
#[inline(always)]
fn bilinear_rows(src: &[u8], w: usize, ty: &[Tap], tx: &[Tap], at: Placed, data: &mut [f32]) {
    let Placed {
        top: pad_top,
        left: pad_left,
        out_w,
    } = at;
    let rw = tx.len();
    let row_len = w * CHANNELS;
    for (oy, t) in ty.iter().enumerate() {
        let row0 = &src[t.i0 * row_len..(t.i0 + 1) * row_len];
        let row1 = &src[t.i1 * row_len..(t.i1 + 1) * row_len];
        let out_start = ((pad_top + oy) * out_w + pad_left) * CHANNELS;
        let out_row = &mut data[out_start..out_start + rw * CHANNELS];
        for (out_px, s) in out_row.chunks_exact_mut(CHANNELS).zip(tx.iter()) {
            let (a0, a1) = (s.i0 * CHANNELS, s.i1 * CHANNELS);
            for (c, out) in out_px.iter_mut().enumerate() {
                // torch's generic kernel: interpolate along W within each of the two rows,
                // then combine the rows along H. Samples become floats as they are read,
                // the same `k / 255` torch computes for the whole image first.
                let (p00, p01) = (unit_u8(row0[a0 + c]), unit_u8(row0[a1 + c]));
                let (p10, p11) = (unit_u8(row1[a0 + c]), unit_u8(row1[a1 + c]));
                let top = lerp(p00, p01, s.w0, s.w1);
                let bottom = lerp(p10, p11, s.w0, s.w1);
                *out = lerp(top, bottom, t.w0, t.w1).clamp(0.0, 1.0);
            }
        }
    }
}

/// Converts HWC `[0, 1]` to CHW `[-1, 1]` (`x * 2 - 1`), the layout and range SigLIP takes.
pub fn to_chw_signed(img: &ImageF32) -> Vec<f32> {
    let plane = img.height * img.width;
    let mut out = vec![0.0f32; plane * CHANNELS];
    let (r, rest) = out.split_at_mut(plane);
    let (g, b) = rest.split_at_mut(plane);
    for (i, px) in img.data.chunks_exact(CHANNELS).enumerate() {
        r[i] = px[0] * 2.0 - 1.0;
        g[i] = px[1] * 2.0 - 1.0;
        b[i] = px[2] * 2.0 - 1.0;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn taps_match_torch_rules() {
        // 4 -> 2: scale 2, src = 2 * (d + 0.5) - 0.5 = 0.5, 2.5.
        let t = taps(4, 2);
        assert_eq!((t[0].i0, t[0].i1), (0, 1));
        assert_eq!((t[0].w0, t[0].w1), (0.5, 0.5));
        assert_eq!((t[1].i0, t[1].i1), (2, 3));
        // 1 -> 3: every tap reads sample 0 with weight 1.
        for s in taps(1, 3) {
            assert_eq!((s.i0, s.i1), (0, 0));
            assert_eq!(s.w0 + s.w1, 1.0);
        }
    }

    #[test]
    fn chw_signed_layout() {
        let img = ImageF32 {
            height: 1,
            width: 2,
            data: vec![0.0, 0.5, 1.0, 1.0, 0.5, 0.0],
        };
        assert_eq!(to_chw_signed(&img), vec![-1.0, 1.0, 0.0, 0.0, 1.0, -1.0]);
    }
}
