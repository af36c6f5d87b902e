//! Proto requests -> validated domain values.
//!
//! Invariants: every request message is destructured field by field, so a field added to
//! the proto is a compile error here until it is handled; every rule that fails answers
//! [`EngineError::InvalidInput`] naming the field by its path in the request (e.g.
//! `observation.images[1].camera`) and the rule with its bound and the value received.
//! What passes here is within the model's shapes and the server's limits (SPEC section 9),
//! so bad input never reaches the model as a panic or an `Internal`.

use std::io::Cursor;

use super::pb;
use crate::engine::error::EngineError;
use crate::engine::service::{ActOptions, ChunkPairs, ClutchMode, EngineInfo, NoiseSpec, Selector};
use crate::model::{Pixels, RawImage, RawObservation};

/// A validated `PrefillRequest`.
#[derive(Debug, Clone)]
pub struct ValidPrefill {
    pub observation: RawObservation,
}

/// A validated `SampleRequest`.
#[derive(Debug, Clone)]
pub struct ValidSample {
    pub context_id: String,
    pub num_samples: usize,
    /// 0 = the model's default.
    pub num_steps: usize,
    pub noise: NoiseSpec,
}

/// A validated `ActRequest`.
#[derive(Debug, Clone)]
pub struct ValidAct {
    pub observation: RawObservation,
    pub options: ActOptions,
    pub sequence: u64,
}

/// A validated `CompareRequest`: every chunk has the model's shape and finite values.
#[derive(Debug, Clone)]
pub struct ValidCompare {
    pub context_id: String,
    pub pairs: ChunkPairs,
    pub symmetric: bool,
}

/// A validated `ReleaseRequest`.
#[derive(Debug, Clone)]
pub struct ValidRelease {
    pub context_id: String,
}

/// The longest context id accepted (ids handed out are 32 hex digits).
const MAX_CONTEXT_ID_BYTES: usize = 64;

fn invalid(field: impl Into<String>, rule: impl Into<String>) -> EngineError {
    EngineError::invalid(field, rule)
}

/// Validates a `PrefillRequest`.
pub fn prefill(req: pb::PrefillRequest, info: &EngineInfo) -> Result<ValidPrefill, EngineError> {
    let pb::PrefillRequest { observation } = req;
    Ok(ValidPrefill {
        observation: observation_of("observation", observation, info)?,
    })
}

/// Validates a `SampleRequest`.
pub fn sample(req: pb::SampleRequest, info: &EngineInfo) -> Result<ValidSample, EngineError> {
    let pb::SampleRequest {
        context_id,
        num_samples,
        num_steps,
        seed,
        noise,
    } = req;
    let context_id = context_id_of("context_id", context_id)?;
    let max = info.limits.max_samples;
    let n = num_samples as usize;
    if n == 0 || n > max {
        return Err(invalid(
            "num_samples",
            format!("must be in 1..={max}, got {num_samples}"),
        ));
    }
    let num_steps = steps_of("num_steps", num_steps, info)?;
    let noise = noise_of("noise", noise, seed, n, "num_samples", info)?;
    Ok(ValidSample {
        context_id,
        num_samples: n,
        num_steps,
        noise,
    })
}

/// Validates an `ActRequest`.
pub fn act(req: pb::ActRequest, info: &EngineInfo) -> Result<ValidAct, EngineError> {
    let pb::ActRequest {
        observation,
        clutch,
        seed,
        noise,
        sequence,
        keep_context,
    } = req;
    let observation = observation_of("observation", observation, info)?;
    let pb::Clutch {
        mode,
        threshold,
        percentile,
        num_candidates,
        num_steps,
        selector,
        symmetric,
    } = clutch.unwrap_or_default();
    let mode = clutch_mode_of("clutch.mode", mode)?;
    if let Some(t) = threshold {
        if !t.is_finite() || t < 0.0 {
            return Err(invalid(
                "clutch.threshold",
                format!("must be finite and >= 0, got {t}"),
            ));
        }
    }
    if let Some(p) = percentile {
        if !(0.0..=100.0).contains(&p) {
            return Err(invalid(
                "clutch.percentile",
                format!("must be in 0..=100, got {p}"),
            ));
        }
    }
    let max_candidates = info.limits.max_candidates;
    let candidates = num_candidates as usize;
    if candidates == 1 || candidates > max_candidates {
        return Err(invalid(
            "clutch.num_candidates",
            format!("must be in 2..={max_candidates} (0 = default), got {num_candidates}"),
        ));
    }
    let steps = steps_of("clutch.num_steps", num_steps, info)?;
    let selector = selector_of("clutch.selector", selector)?;
    // Explicit noise covers every draw of the step: one in NEVER, the candidates otherwise.
    let (count, count_rule) = match mode {
        ClutchMode::Never => (1, "1 (one sample in CLUTCH_MODE_NEVER)"),
        ClutchMode::Auto | ClutchMode::Always if candidates == 0 => (
            info.default_clutch.num_candidates,
            "the default num_candidates",
        ),
        ClutchMode::Auto | ClutchMode::Always => (candidates, "clutch.num_candidates"),
    };
    let noise = noise_of("noise", noise, seed, count, count_rule, info)?;
    Ok(ValidAct {
        observation,
        options: ActOptions {
            mode,
            threshold,
            percentile,
            num_candidates: candidates,
            selector,
            symmetric,
            steps,
            noise,
            keep_context,
        },
        sequence,
    })
}

/// Validates a `CompareRequest`.
pub fn compare(req: pb::CompareRequest, info: &EngineInfo) -> Result<ValidCompare, EngineError> {
    let pb::CompareRequest {
        context_id,
        pairs,
        symmetric,
    } = req;
    let context_id = context_id_of("context_id", context_id)?;
    let max = info.limits.max_pairs;
    if pairs.is_empty() || pairs.len() > max {
        return Err(invalid(
            "pairs",
            format!("must hold 1..={max} pairs, got {}", pairs.len()),
        ));
    }
    let len = info.policy.horizon * info.policy.action_dim;
    let mut a = Vec::with_capacity(pairs.len() * len);
    let mut b = Vec::with_capacity(pairs.len() * len);
    let count = pairs.len();
    for (k, pair) in pairs.into_iter().enumerate() {
        let pb::ChunkPair { a: ca, b: cb } = pair;
        chunk_into(&format!("pairs[{k}].a"), ca, info, &mut a)?;
        chunk_into(&format!("pairs[{k}].b"), cb, info, &mut b)?;
    }
    Ok(ValidCompare {
        context_id,
        pairs: ChunkPairs { count, a, b },
        symmetric,
    })
}

/// Checks one real-unit chunk against the model's shape and appends its values.
fn chunk_into(
    field: &str,
    chunk: Option<pb::Chunk>,
    info: &EngineInfo,
    out: &mut Vec<f32>,
) -> Result<(), EngineError> {
    let Some(pb::Chunk {
        horizon,
        action_dim,
        values,
    }) = chunk
    else {
        return Err(invalid(field, "is required"));
    };
    let (h, ad) = (info.policy.horizon, info.policy.action_dim);
    if horizon as usize != h {
        return Err(invalid(
            format!("{field}.horizon"),
            format!("must be the model's horizon {h}, got {horizon}"),
        ));
    }
    if action_dim as usize != ad {
        return Err(invalid(
            format!("{field}.action_dim"),
            format!("must be the model's action_dim {ad}, got {action_dim}"),
        ));
    }
    if values.len() != h * ad {
        return Err(invalid(
            format!("{field}.values"),
            format!(
                "must hold horizon*action_dim = {h}*{ad} = {} values, got {}",
                h * ad,
                values.len()
            ),
        ));
    }
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(invalid(
            format!("{field}.values"),
            format!("must be finite, got {} at index {i}", values[i]),
        ));
    }
    out.extend_from_slice(&values);
    Ok(())
}

/// Validates a `ReleaseRequest`.
pub fn release(req: pb::ReleaseRequest) -> Result<ValidRelease, EngineError> {
    let pb::ReleaseRequest { context_id } = req;
    Ok(ValidRelease {
        context_id: context_id_of("context_id", context_id)?,
    })
}

/// A proto `ClutchMode` value.
pub fn clutch_mode_of(field: &str, value: i32) -> Result<ClutchMode, EngineError> {
    match pb::ClutchMode::try_from(value) {
        Ok(pb::ClutchMode::Auto) => Ok(ClutchMode::Auto),
        Ok(pb::ClutchMode::Never) => Ok(ClutchMode::Never),
        Ok(pb::ClutchMode::Always) => Ok(ClutchMode::Always),
        Err(_) => Err(invalid(
            field,
            format!("must be a ClutchMode value (0..=2), got {value}"),
        )),
    }
}

/// A proto `Selector` value.
pub fn selector_of(field: &str, value: i32) -> Result<Selector, EngineError> {
    match pb::Selector::try_from(value) {
        Ok(pb::Selector::Default) => Ok(Selector::Default),
        Ok(pb::Selector::Critic) => Ok(Selector::Critic),
        Ok(pb::Selector::Medoid) => Ok(Selector::Medoid),
        Err(_) => Err(invalid(
            field,
            format!("must be a Selector value (0..=2), got {value}"),
        )),
    }
}

fn context_id_of(field: &str, id: String) -> Result<String, EngineError> {
    if id.is_empty() {
        return Err(invalid(field, "is required (the id returned by Prefill)"));
    }
    if id.len() > MAX_CONTEXT_ID_BYTES {
        return Err(invalid(
            field,
            format!(
                "must be at most {MAX_CONTEXT_ID_BYTES} bytes, got {}",
                id.len()
            ),
        ));
    }
    Ok(id)
}

fn steps_of(field: &str, steps: u32, info: &EngineInfo) -> Result<usize, EngineError> {
    let max = info.limits.max_steps;
    if steps as usize > max {
        return Err(invalid(
            field,
            format!("must be in 1..={max} (0 = default), got {steps}"),
        ));
    }
    Ok(steps as usize)
}

fn noise_of(
    field: &str,
    noise: Option<pb::Noise>,
    seed: Option<u64>,
    count: usize,
    count_rule: &str,
    info: &EngineInfo,
) -> Result<NoiseSpec, EngineError> {
    let Some(pb::Noise {
        count: got_count,
        horizon,
        dim,
        values,
    }) = noise
    else {
        return Ok(NoiseSpec::seed_or_random(seed));
    };
    let p = &info.policy;
    if got_count as usize != count {
        return Err(invalid(
            format!("{field}.count"),
            format!("must equal {count_rule} = {count}, got {got_count}"),
        ));
    }
    if horizon as usize != p.horizon {
        return Err(invalid(
            format!("{field}.horizon"),
            format!(
                "must equal the model's horizon {}, got {horizon}",
                p.horizon
            ),
        ));
    }
    if dim as usize != p.max_action_dim {
        return Err(invalid(
            format!("{field}.dim"),
            format!("must equal max_action_dim {}, got {dim}", p.max_action_dim),
        ));
    }
    let want = count * p.horizon * p.max_action_dim;
    if values.len() != want {
        return Err(invalid(
            format!("{field}.values"),
            format!(
                "must hold count*horizon*dim = {count}*{}*{} = {want} values, got {}",
                p.horizon,
                p.max_action_dim,
                values.len()
            ),
        ));
    }
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(invalid(format!("{field}.values[{i}]"), "must be finite"));
    }
    Ok(NoiseSpec::Explicit(values))
}

fn observation_of(
    field: &str,
    obs: Option<pb::Observation>,
    info: &EngineInfo,
) -> Result<RawObservation, EngineError> {
    let pb::Observation {
        images,
        state,
        instruction,
        token_ids,
    } = obs.ok_or_else(|| invalid(field, "is required"))?;
    let p = &info.policy;
    if images.is_empty() {
        return Err(invalid(
            format!("{field}.images"),
            format!(
                "at least one image is required (cameras: {})",
                p.cameras.join(", ")
            ),
        ));
    }
    let mut seen = vec![false; p.cameras.len()];
    let images = images
        .into_iter()
        .enumerate()
        .map(|(i, image)| image_of(&format!("{field}.images[{i}]"), image, info, &mut seen))
        .collect::<Result<Vec<_>, _>>()?;
    if state.len() != p.state_dim {
        return Err(invalid(
            format!("{field}.state"),
            format!(
                "must have state_dim = {} values, got {}",
                p.state_dim,
                state.len()
            ),
        ));
    }
    if let Some(i) = state.iter().position(|v| !v.is_finite()) {
        return Err(invalid(format!("{field}.state[{i}]"), "must be finite"));
    }
    let max_bytes = info.limits.max_instruction_bytes;
    if instruction.len() > max_bytes {
        return Err(invalid(
            format!("{field}.instruction"),
            format!(
                "must be at most {max_bytes} bytes, got {}",
                instruction.len()
            ),
        ));
    }
    if let Some((i, id)) = token_ids
        .iter()
        .enumerate()
        .find(|(_, id)| **id as usize >= p.vocab_size)
    {
        return Err(invalid(
            format!("{field}.token_ids[{i}]"),
            format!(
                "must be below the vocabulary size {}, got {id}",
                p.vocab_size
            ),
        ));
    }
    Ok(RawObservation {
        images,
        state,
        instruction,
        token_ids,
    })
}

fn image_of(
    field: &str,
    image: pb::Image,
    info: &EngineInfo,
    seen: &mut [bool],
) -> Result<RawImage, EngineError> {
    let pb::Image {
        camera,
        height,
        width,
        pixels,
    } = image;
    let cameras = &info.policy.cameras;
    let Some(index) = cameras.iter().position(|c| *c == camera) else {
        return Err(invalid(
            format!("{field}.camera"),
            format!("unknown camera {camera:?}; the model's cameras are {cameras:?}"),
        ));
    };
    if std::mem::replace(&mut seen[index], true) {
        return Err(invalid(
            format!("{field}.camera"),
            format!("camera {camera:?} is sent more than once"),
        ));
    }
    let max = info.limits.max_image_side;
    let side_rule = |name: &str, v: u32| {
        invalid(
            format!("{field}.{name}"),
            format!("must be in 1..={max}, got {v}"),
        )
    };
    let pixels = match pixels {
        None => {
            return Err(invalid(
                format!("{field}.pixels"),
                "one of rgb8 or encoded is required",
            ));
        }
        Some(pb::image::Pixels::Rgb8(data)) => {
            if !(1..=max).contains(&height) {
                return Err(side_rule("height", height));
            }
            if !(1..=max).contains(&width) {
                return Err(side_rule("width", width));
            }
            let want = height as usize * width as usize * 3;
            if data.len() != want {
                return Err(invalid(
                    format!("{field}.rgb8"),
                    format!(
                        "must hold height*width*3 = {height}*{width}*3 = {want} bytes, got {}",
                        data.len()
                    ),
                ));
            }
            Pixels::Rgb8 {
                height,
                width,
                data,
            }
        }
        Some(pb::image::Pixels::Encoded(data)) => {
            let (w, h) = encoded_dimensions(&format!("{field}.encoded"), &data)?;
            if !(1..=max).contains(&w) || !(1..=max).contains(&h) {
                return Err(invalid(
                    format!("{field}.encoded"),
                    format!("image sides must be in 1..={max}, got {w}x{h} (width x height)"),
                ));
            }
            // height and width are optional for an encoded image, but must not lie.
            if height != 0 && height != h {
                return Err(invalid(
                    format!("{field}.height"),
                    format!("must be 0 or the encoded image's height {h}, got {height}"),
                ));
            }
            if width != 0 && width != w {
                return Err(invalid(
                    format!("{field}.width"),
                    format!("must be 0 or the encoded image's width {w}, got {width}"),
                ));
            }
            Pixels::Encoded(data)
        }
    };
    Ok(RawImage { camera, pixels })
}

/// `(width, height)` from a JPEG or PNG header, without decoding the pixels.
fn encoded_dimensions(field: &str, data: &[u8]) -> Result<(u32, u32), EngineError> {
    let reader = image::ImageReader::new(Cursor::new(data))
        .with_guessed_format()
        .map_err(|e| invalid(field, format!("cannot read the image: {e}")))?;
    match reader.format() {
        Some(image::ImageFormat::Png | image::ImageFormat::Jpeg) => {}
        _ => return Err(invalid(field, "must be a JPEG or PNG file")),
    }
    reader
        .into_dimensions()
        .map_err(|e| invalid(field, format!("cannot read the image header: {e}")))
}

#[cfg(test)]
mod tests {

    use super::*;

    fn info() -> EngineInfo {
        EngineInfo::example_pi0(1024)
    }

    fn image(camera: &str, h: u32, w: u32) -> pb::Image {
        pb::Image {
            camera: camera.into(),
            height: h,
            width: w,
            pixels: Some(pb::image::Pixels::Rgb8(vec![0; (h * w * 3) as usize])),
        }
    }

    fn observation() -> pb::Observation {
        pb::Observation {
            images: vec![image("base_0_rgb", 4, 6)],
            state: vec![0.5; 8],
            instruction: "pick up the cube".into(),
            token_ids: vec![],
        }
    }

    fn prefill_err(obs: pb::Observation) -> (String, String) {
        let req = pb::PrefillRequest {
            observation: Some(obs),
        };
        match prefill(req, &info()) {
            Err(EngineError::InvalidInput { field, rule }) => (field, rule),
            other => panic!("expected InvalidInput, got {other:?}"),
        }
    }

    fn png(w: u32, h: u32) -> Vec<u8> {
        let img = image::RgbImage::new(w, h);
        let mut out = Vec::new();
        img.write_to(&mut Cursor::new(&mut out), image::ImageFormat::Png)
            .unwrap();
        out
    }

    #[test]
    fn a_good_observation_passes() {
        let v = prefill(
            pb::PrefillRequest {
                observation: Some(observation()),
            },
            &info(),
        )
        .unwrap();
        assert_eq!(v.observation.images.len(), 1);
        assert_eq!(v.observation.state, vec![0.5; 8]);
    }

    #[test]
    fn observation_rules_name_the_field() {
        let (f, _) = match prefill(pb::PrefillRequest { observation: None }, &info()) {
            Err(EngineError::InvalidInput { field, rule }) => (field, rule),
            other => panic!("{other:?}"),
        };
        assert_eq!(f, "observation");

        let mut o = observation();
        o.images.clear();
        let (f, r) = prefill_err(o);
        assert_eq!(f, "observation.images");
        assert!(r.contains("at least one image"), "{r}");

        let mut o = observation();
        o.images.push(image("top", 2, 2));
        let (f, r) = prefill_err(o);
        assert_eq!(f, "observation.images[1].camera");
        assert!(r.contains("unknown camera \"top\""), "{r}");

        let mut o = observation();
        o.images.push(image("base_0_rgb", 2, 2));
        let (f, r) = prefill_err(o);
        assert_eq!(f, "observation.images[1].camera");
        assert!(r.contains("more than once"), "{r}");

        let mut o = observation();
        o.images[0].height = 0;
        o.images[0].pixels = Some(pb::image::Pixels::Rgb8(vec![]));
        assert_eq!(prefill_err(o).0, "observation.images[0].height");

        let mut o = observation();
        o.images[0].width = 4097;
        assert_eq!(prefill_err(o).0, "observation.images[0].width");

        let mut o = observation();
        o.images[0].pixels = Some(pb::image::Pixels::Rgb8(vec![0; 5]));
        let (f, r) = prefill_err(o);
        assert_eq!(f, "observation.images[0].rgb8");
        assert!(r.contains("4*6*3 = 72"), "{r}");

        let mut o = observation();
        o.images[0].pixels = None;
        assert_eq!(prefill_err(o).0, "observation.images[0].pixels");

        let mut o = observation();
        o.state.pop();
        let (f, r) = prefill_err(o);
        assert_eq!(f, "observation.state");
        assert!(r.contains("state_dim = 8"), "{r}");

        let mut o = observation();
        o.state[3] = f32::NAN;
        assert_eq!(prefill_err(o).0, "observation.state[3]");

        let mut o = observation();
        o.instruction = "x".repeat(4097);
        assert_eq!(prefill_err(o).0, "observation.instruction");

        let mut o = observation();
        o.token_ids = vec![1, 2, 1024];
        let (f, r) = prefill_err(o);
        assert_eq!(f, "observation.token_ids[2]");
        assert!(r.contains("1024"), "{r}");
    }

    #[test]
    fn encoded_images_are_checked_from_their_header() {
        let mut o = observation();
        o.images[0] = pb::Image {
            camera: "base_0_rgb".into(),
            height: 0,
            width: 0,
            pixels: Some(pb::image::Pixels::Encoded(png(5, 3))),
        };
        assert!(prefill(
            pb::PrefillRequest {
                observation: Some(o.clone())
            },
            &info()
        )
        .is_ok());

        o.images[0].height = 4;
        assert_eq!(prefill_err(o.clone()).0, "observation.images[0].height");

        o.images[0].height = 0;
        o.images[0].pixels = Some(pb::image::Pixels::Encoded(b"not an image".to_vec()));
        assert_eq!(prefill_err(o).0, "observation.images[0].encoded");
    }

    fn sample_req() -> pb::SampleRequest {
        pb::SampleRequest {
            context_id: "00112233445566778899aabbccddeeff".into(),
            num_samples: 2,
            num_steps: 0,
            seed: Some(7),
            noise: None,
        }
    }

    fn sample_err(req: pb::SampleRequest) -> String {
        match sample(req, &info()) {
            Err(EngineError::InvalidInput { field, .. }) => field,
            other => panic!("expected InvalidInput, got {other:?}"),
        }
    }

    #[test]
    fn sample_rules() {
        let v = sample(sample_req(), &info()).unwrap();
        assert_eq!(v.noise, NoiseSpec::Seed(7));
        assert_eq!(v.num_steps, 0);

        let mut r = sample_req();
        r.context_id.clear();
        assert_eq!(sample_err(r), "context_id");
        let mut r = sample_req();
        r.num_samples = 0;
        assert_eq!(sample_err(r), "num_samples");
        let mut r = sample_req();
        r.num_samples = 65;
        assert_eq!(sample_err(r), "num_samples");
        let mut r = sample_req();
        r.num_steps = 101;
        assert_eq!(sample_err(r), "num_steps");

        let noise = |count, horizon, dim, len| pb::Noise {
            count,
            horizon,
            dim,
            values: vec![0.1; len],
        };
        let mut r = sample_req();
        r.noise = Some(noise(2, 50, 32, 3200));
        assert!(
            matches!(sample(r, &info()).unwrap().noise, NoiseSpec::Explicit(v) if v.len() == 3200)
        );
        let mut r = sample_req();
        r.noise = Some(noise(1, 50, 32, 1600));
        assert_eq!(sample_err(r), "noise.count");
        let mut r = sample_req();
        r.noise = Some(noise(2, 49, 32, 3136));
        assert_eq!(sample_err(r), "noise.horizon");
        let mut r = sample_req();
        r.noise = Some(noise(2, 50, 7, 700));
        assert_eq!(sample_err(r), "noise.dim");
        let mut r = sample_req();
        r.noise = Some(noise(2, 50, 32, 3199));
        assert_eq!(sample_err(r), "noise.values");
        let mut r = sample_req();
        let mut n = noise(2, 50, 32, 3200);
        n.values[17] = f32::INFINITY;
        r.noise = Some(n);
        assert_eq!(sample_err(r), "noise.values[17]");
    }

    #[test]
    fn act_rules() {
        let req = |clutch: pb::Clutch| pb::ActRequest {
            observation: Some(observation()),
            clutch: Some(clutch),
            seed: None,
            noise: None,
            sequence: 9,
            keep_context: false,
        };
        let never = pb::Clutch {
            mode: pb::ClutchMode::Never as i32,
            ..Default::default()
        };
        let v = act(req(never), &info()).unwrap();
        assert_eq!(v.options.mode, ClutchMode::Never);
        assert_eq!(v.sequence, 9);
        assert!(matches!(v.options.noise, NoiseSpec::Seed(_)));

        let field = |c: pb::Clutch| match act(req(c), &info()) {
            Err(EngineError::InvalidInput { field, .. }) => field,
            other => panic!("expected InvalidInput, got {other:?}"),
        };
        assert_eq!(field(pb::Clutch { mode: 5, ..never }), "clutch.mode");
        assert_eq!(
            field(pb::Clutch {
                selector: 9,
                ..never
            }),
            "clutch.selector"
        );
        assert_eq!(
            field(pb::Clutch {
                threshold: Some(-1.0),
                ..never
            }),
            "clutch.threshold"
        );
        assert_eq!(
            field(pb::Clutch {
                threshold: Some(f32::NAN),
                ..never
            }),
            "clutch.threshold"
        );
        assert_eq!(
            field(pb::Clutch {
                percentile: Some(100.5),
                ..never
            }),
            "clutch.percentile"
        );
        assert_eq!(
            field(pb::Clutch {
                num_candidates: 1,
                ..never
            }),
            "clutch.num_candidates"
        );
        assert_eq!(
            field(pb::Clutch {
                num_candidates: 65,
                ..never
            }),
            "clutch.num_candidates"
        );
        assert_eq!(
            field(pb::Clutch {
                num_steps: 101,
                ..never
            }),
            "clutch.num_steps"
        );

        // NEVER draws one chunk, so explicit noise has count 1.
        let mut r = req(never);
        r.noise = Some(pb::Noise {
            count: 2,
            horizon: 50,
            dim: 32,
            values: vec![0.0; 3200],
        });
        match act(r, &info()) {
            Err(EngineError::InvalidInput { field, rule }) => {
                assert_eq!(field, "noise.count");
                assert!(rule.contains("CLUTCH_MODE_NEVER"), "{rule}");
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn compare_rules() {
        let chunk = || pb::Chunk {
            horizon: 50,
            action_dim: 7,
            values: vec![0.5; 350],
        };
        let req = |pairs: Vec<pb::ChunkPair>| pb::CompareRequest {
            context_id: "abc".into(),
            pairs,
            symmetric: true,
        };
        let good = || pb::ChunkPair {
            a: Some(chunk()),
            b: Some(chunk()),
        };
        let v = compare(req(vec![good(), good()]), &info()).unwrap();
        assert_eq!(v.pairs.count, 2);
        assert_eq!((v.pairs.a.len(), v.pairs.b.len()), (700, 700));
        assert!(v.symmetric);
        let field = |r: pb::CompareRequest| match compare(r, &info()) {
            Err(EngineError::InvalidInput { field, .. }) => field,
            other => panic!("{other:?}"),
        };
        assert_eq!(field(req(vec![])), "pairs");
        assert_eq!(field(req(vec![good(); 257])), "pairs");
        let mut bad = good();
        bad.b = None;
        assert_eq!(field(req(vec![good(), bad])), "pairs[1].b");
        let mut bad = good();
        bad.a.as_mut().unwrap().horizon = 49;
        assert_eq!(field(req(vec![bad])), "pairs[0].a.horizon");
        let mut bad = good();
        bad.b.as_mut().unwrap().values[3] = f32::INFINITY;
        assert_eq!(
            field(req(vec![good(), good(), good(), bad])),
            "pairs[3].b.values"
        );
        let mut r = req(vec![good()]);
        r.context_id.clear();
        assert_eq!(field(r), "context_id");
    }
}
