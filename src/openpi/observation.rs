//! One openpi observation frame (msgpack-numpy, already checked by [`super::codec::check`])
//! decoded into the engine's `RawObservation`, its seed and its `rtc/...` keys, through a
//! [`Mapping`]; the frame limits the observation contract gives.

use rmpv::Value;

use super::codec::{self, err, CodecError};
use super::mapping::{Mapping, RTC_KEY};
use super::names::OpenpiNames;
use crate::domain::{Pixels, RawImage, RawObservation};
use crate::engine::{ChunkInput, EngineInfo, RtcOptions, RtcSchedule};

/// Looks `path` up in `map`: the flat key first, then nested maps split at `/`.
fn lookup<'a>(map: &'a [(Value, Value)], path: &str) -> Option<&'a Value> {
    if let Some(v) = codec::get(map, path) {
        return Some(v);
    }
    let mut from = 0;
    while let Some(i) = path[from..].find('/') {
        let (head, rest) = (&path[..from + i], &path[from + i + 1..]);
        if let Some(Value::Map(inner)) = codec::get(map, head) {
            if let Some(v) = lookup(inner, rest) {
                return Some(v);
            }
        }
        from += i + 1;
    }
    None
}

/// One decoded observation (not yet validated: see [`crate::engine::Observation`]), the
/// request's seed, if any, and the names of its parts.
#[derive(Debug, Clone)]
pub struct Decoded {
    pub observation: RawObservation,
    pub seed: Option<u64>,
    pub names: OpenpiNames,
    /// Real-time chunking, when the observation has any `rtc/...` key.
    pub rtc: Option<RtcOptions>,
}

const RTC_KEYS: [&str; 7] = [
    "prev_chunk",
    "inference_delay",
    "execution_horizon",
    "schedule",
    "max_guidance_weight",
    "executed_steps",
    "control_period_s",
];

/// The `rtc/...` keys of an observation (`None` without any). Only the encoding is
/// checked here; the rules are the engine's ([`crate::engine::Rtc::new`]).
fn rtc_options(map: &[(Value, Value)]) -> Result<Option<RtcOptions>, CodecError> {
    let key = |k: &str| format!("{RTC_KEY}/{k}");
    let found = |k: &str| lookup(map, &key(k)).filter(|v| !v.is_nil());
    if !RTC_KEYS.iter().any(|k| found(k).is_some()) {
        return Ok(None);
    }
    let int = |k: &str| -> Result<Option<usize>, CodecError> {
        found(k)
            .map(|v| {
                codec::npgeneric(v)
                    .unwrap_or(v)
                    .as_u64()
                    .and_then(|n| usize::try_from(n).ok())
                    .ok_or_else(|| err(key(k), "must be an integer >= 0"))
            })
            .transpose()
    };
    let float = |k: &str| -> Result<Option<f32>, CodecError> {
        found(k)
            .map(|v| {
                codec::npgeneric(v)
                    .unwrap_or(v)
                    .as_f64()
                    .map(|x| x as f32)
                    .ok_or_else(|| err(key(k), "must be a number"))
            })
            .transpose()
    };
    let prev_chunk = match found("prev_chunk") {
        None => None,
        Some(v) => {
            let field = key("prev_chunk");
            let a = codec::ndarray(&field, v)?
                .ok_or_else(|| err(&field, "must be a msgpack-numpy array [L, action_dim]"))?;
            let [l, dim] = a.shape[..] else {
                return Err(err(
                    &field,
                    format!("must have shape [L, action_dim], got {:?}", a.shape),
                ));
            };
            Some(ChunkInput {
                horizon: l,
                action_dim: dim,
                values: a.to_f64().into_iter().map(|x| x as f32).collect(),
            })
        }
    };
    let schedule = match found("schedule") {
        None => RtcSchedule::Linear,
        Some(v) => {
            let s = codec::string(&key("schedule"), v)?;
            RtcSchedule::parse(&s).ok_or_else(|| {
                err(
                    key("schedule"),
                    format!("must be one of ZEROS, ONES, LINEAR, EXP, got {s:?}"),
                )
            })?
        }
    };
    Ok(Some(RtcOptions {
        prev_chunk,
        inference_delay: int("inference_delay")?,
        execution_horizon: int("execution_horizon")?.unwrap_or(0),
        schedule,
        max_guidance_weight: float("max_guidance_weight")?,
        executed_steps: int("executed_steps")?.unwrap_or(0),
        control_period_s: float("control_period_s")?.unwrap_or(0.0),
    }))
}

/// Keys an observation may carry beyond the mapped ones, the seed and the `rtc/...` keys
/// (clients add their own, e.g. openpi's examples send `observation/joint_velocity`).
pub const EXTRA_KEYS: usize = 16;
/// msgpack values one key may take: a msgpack-numpy array is a map of 4 keys and 4 values
/// plus its shape's dims (up to 4), the key itself, a nested map's head.
pub const ELEMENTS_PER_KEY: usize = 16;
/// Nesting of arrays and maps a frame may have: an observation map, a nested map
/// (`images` -> `cam_high`), a msgpack-numpy map, its shape is 4; state as a list of
/// lists one more.
pub const MAX_DEPTH: usize = 8;

/// What an observation frame may hold before it is built (see [`codec::check`]), from the
/// observation contract: [`ELEMENTS_PER_KEY`] for each key the mapping reads (cameras,
/// state, prompt), the seed, the `rtc/...` keys and [`EXTRA_KEYS`], plus four per state
/// value (a state sent as a plain msgpack list counts each number; images and `rtc/prev_chunk`
/// must be msgpack-numpy, whose data is one bin). The tiny PI0 with LIBERO keys: 480.
pub fn frame_limits(mapping: &Mapping, info: &EngineInfo) -> codec::FrameLimits {
    let keys = mapping.camera_keys(&info.policy.cameras).len()
        + mapping.state.len()
        + 2
        + RTC_KEYS.len()
        + EXTRA_KEYS;
    codec::FrameLimits {
        max_elements: ELEMENTS_PER_KEY * keys + 4 * info.policy.state_dim,
        max_depth: MAX_DEPTH,
    }
}

/// Decodes one openpi observation frame into the model's terms: the mapped images, the
/// concatenated state and the prompt. Only the msgpack-numpy encoding is checked here; the
/// observation's rules are the engine's ([`crate::engine::Observation::new`] with
/// [`Decoded::names`]).
pub fn decode_observation(
    frame: &[u8],
    mapping: &Mapping,
    info: &EngineInfo,
) -> Result<Decoded, CodecError> {
    // Refuse a frame by its markers before its tree is built (~50 bytes per element).
    codec::check(frame, frame_limits(mapping, info))?;
    let v = codec::decode(frame)?;
    let Value::Map(map) = &v else {
        return Err(err("observation", "must be a msgpack map"));
    };
    let p = &info.policy;
    let mut images = Vec::new();
    let mut image_keys = Vec::new();
    for (key, camera) in mapping.camera_keys(&p.cameras) {
        let Some(value) = lookup(map, &key) else {
            continue;
        };
        images.push(image(&key, camera, value)?);
        image_keys.push(key);
    }
    let mut state = Vec::new();
    for key in &mapping.state {
        let value = lookup(map, key).ok_or_else(|| err(key.as_str(), "is required (the state)"))?;
        state.extend(codec::numbers(key, value)?);
    }
    let instruction = match lookup(map, &mapping.prompt) {
        Some(v) => codec::string(&mapping.prompt, v)?,
        None => String::new(),
    };
    let seed = match codec::get(map, "seed") {
        None | Some(Value::Nil) => None,
        Some(v) => Some(
            codec::npgeneric(v)
                .unwrap_or(v)
                .as_u64()
                .ok_or_else(|| err("seed", "must be an integer >= 0"))?,
        ),
    };
    let rtc = rtc_options(map)?;
    Ok(Decoded {
        rtc,
        observation: RawObservation {
            images,
            // Out-of-range values become infinite: the engine's finiteness rule names them.
            state: state.into_iter().map(|v| v as f32).collect(),
            instruction,
            token_ids: Vec::new(),
        },
        seed,
        names: OpenpiNames {
            image_keys,
            state: mapping.state.join(" + "),
            prompt: mapping.prompt.clone(),
        },
    })
}

/// A uint8 image (HWC, or CHW when the last dim is not 3 and the first is) -> rgb8 HWC.
/// Float images in [0, 1] are scaled to 0..255.
fn image(key: &str, camera: String, v: &Value) -> Result<RawImage, CodecError> {
    let a = codec::ndarray(key, v)?
        .ok_or_else(|| err(key, "must be a msgpack-numpy array (uint8 HWC or CHW)"))?;
    let (chw, h, w) = match a.shape.as_slice() {
        [h, w, 3] => (false, *h, *w),
        [3, h, w] => (true, *h, *w),
        other => {
            return Err(err(
                key,
                format!("must have shape [H, W, 3] or [3, H, W], got {other:?}"),
            ))
        }
    };
    let (Ok(height), Ok(width)) = (u32::try_from(h), u32::try_from(w)) else {
        return Err(err(key, format!("image sides {h}x{w} are out of range")));
    };
    let bytes: Vec<u8> = match a.dtype {
        codec::Dtype::U8 => a.data,
        codec::Dtype::F32 | codec::Dtype::F64 => {
            let f = a.to_f64();
            if let Some(i) = f.iter().position(|x| !(0.0..=1.0).contains(x)) {
                return Err(err(
                    key,
                    format!("a float image must be in [0, 1], element {i} is {}", f[i]),
                ));
            }
            f.into_iter().map(|x| (x * 255.0).round() as u8).collect()
        }
        d => {
            return Err(err(
                key,
                format!("must be uint8 (or float in [0, 1]), got {}", d.as_str()),
            ))
        }
    };
    let data = if chw {
        let mut out = vec![0u8; h * w * 3];
        for c in 0..3 {
            for y in 0..h {
                for x in 0..w {
                    out[(y * w + x) * 3 + c] = bytes[(c * h + y) * w + x];
                }
            }
        }
        out
    } else {
        bytes
    };
    Ok(RawImage {
        camera,
        pixels: Pixels::Rgb8 {
            height,
            width,
            data,
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::{Field, FieldNames};
    use crate::openpi::mapping::{OpenpiOptions, Preset};

    fn info() -> EngineInfo {
        EngineInfo::example_pi0(1024)
    }

    fn u8_image(shape: &[usize], fill: impl Fn(usize) -> u8) -> Value {
        let n: usize = shape.iter().product();
        Value::Map(vec![
            (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
            (
                Value::Binary(b"data".to_vec()),
                Value::Binary((0..n).map(fill).collect()),
            ),
            (Value::Binary(b"dtype".to_vec()), Value::from("|u1")),
            (
                Value::Binary(b"shape".to_vec()),
                Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
            ),
        ])
    }

    fn f64_array(v: &[f64]) -> Value {
        Value::Map(vec![
            (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
            (
                Value::Binary(b"data".to_vec()),
                Value::Binary(v.iter().flat_map(|x| x.to_le_bytes()).collect()),
            ),
            (Value::Binary(b"dtype".to_vec()), Value::from("<f8")),
            (
                Value::Binary(b"shape".to_vec()),
                Value::Array(vec![Value::from(v.len() as u64)]),
            ),
        ])
    }

    #[test]
    fn libero_observation_maps_to_cameras_state_and_prompt() {
        let frame = codec::encode(&codec::map(vec![
            ("observation/image", u8_image(&[4, 5, 3], |i| i as u8)),
            ("observation/wrist_image", u8_image(&[4, 5, 3], |_| 9)),
            ("observation/state", f64_array(&[0.5; 8])),
            ("prompt", Value::from("pick up the cube")),
            ("seed", Value::from(7)),
        ]));
        let d = decode_observation(&frame, &Preset::Libero.mapping(), &info()).unwrap();
        assert_eq!(d.seed, Some(7));
        let o = d.observation;
        assert_eq!(o.instruction, "pick up the cube");
        assert_eq!(o.state, vec![0.5; 8]);
        assert_eq!(o.images.len(), 2);
        assert_eq!(o.images[0].camera, "base_0_rgb");
        assert_eq!(o.images[1].camera, "left_wrist_0_rgb");
        let Pixels::Rgb8 {
            height,
            width,
            data,
        } = &o.images[0].pixels
        else {
            panic!()
        };
        assert_eq!((*height, *width), (4, 5));
        assert_eq!(data[7], 7);
    }

    #[test]
    fn rtc_keys_flat_or_nested_turn_rtc_on() {
        let base = || {
            vec![
                ("observation/image", u8_image(&[4, 5, 3], |i| i as u8)),
                ("observation/state", f64_array(&[0.5; 8])),
            ]
        };
        let m = Preset::Libero.mapping();
        let none = decode_observation(&codec::encode(&codec::map(base())), &m, &info()).unwrap();
        assert!(none.rtc.is_none());
        // A nested map: the left-over [2, 3] (f64), the delay as a plain int, a schedule.
        let mut nested = base();
        let prev = Value::Map(vec![
            (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
            (
                Value::Binary(b"data".to_vec()),
                Value::Binary(
                    [1.0f64, 2.0, 3.0, 4.0, 5.0, 6.0]
                        .iter()
                        .flat_map(|x| x.to_le_bytes())
                        .collect(),
                ),
            ),
            (Value::Binary(b"dtype".to_vec()), Value::from("<f8")),
            (
                Value::Binary(b"shape".to_vec()),
                Value::Array(vec![Value::from(2u64), Value::from(3u64)]),
            ),
        ]);
        nested.push((
            "rtc",
            codec::map(vec![
                ("prev_chunk", prev),
                ("inference_delay", Value::from(1)),
                ("schedule", Value::from("exp")),
            ]),
        ));
        let d = decode_observation(&codec::encode(&codec::map(nested)), &m, &info()).unwrap();
        let r = d.rtc.expect("rtc on");
        let p = r.prev_chunk.expect("prev_chunk");
        assert_eq!((p.horizon, p.action_dim), (2, 3));
        assert_eq!(p.values, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        assert_eq!(r.inference_delay, Some(1));
        assert_eq!(r.schedule, RtcSchedule::Exp);
        // A flat key alone turns it on, the left-over left to the connection.
        let mut flat = base();
        flat.push(("rtc/executed_steps", Value::from(4)));
        let d = decode_observation(&codec::encode(&codec::map(flat)), &m, &info()).unwrap();
        let r = d.rtc.expect("rtc on");
        assert!(r.prev_chunk.is_none());
        assert_eq!(r.executed_steps, 4);
        // Bad encodings name the key.
        for (key, v, want) in [
            (
                "rtc/schedule",
                Value::from("CUBIC"),
                "rtc/schedule: must be one of",
            ),
            (
                "rtc/inference_delay",
                Value::from(-1),
                "rtc/inference_delay: must be an integer",
            ),
            (
                "rtc/prev_chunk",
                f64_array(&[1.0, 2.0]),
                "rtc/prev_chunk: must have shape [L, action_dim]",
            ),
        ] {
            let mut bad = base();
            bad.push((key, v));
            let e = decode_observation(&codec::encode(&codec::map(bad)), &m, &info()).unwrap_err();
            assert!(e.to_string().contains(want), "{e}");
        }
        // The engine's rules name the openpi key.
        assert_eq!(
            OpenpiNames::default().name(Field::Rtc(crate::engine::RtcPart::InferenceDelay)),
            "rtc/inference_delay"
        );
    }

    #[test]
    fn droid_state_is_concatenated_and_aloha_images_are_chw_in_a_nested_map() {
        let frame = codec::encode(&codec::map(vec![
            (
                "observation/exterior_image_1_left",
                u8_image(&[2, 2, 3], |_| 1),
            ),
            ("observation/joint_position", f64_array(&[0.1; 7])),
            ("observation/gripper_position", f64_array(&[1.0])),
        ]));
        let d = decode_observation(&frame, &Preset::Droid.mapping(), &info()).unwrap();
        assert_eq!(d.observation.images.len(), 1);
        assert_eq!(d.observation.state.len(), 8);
        assert_eq!(d.observation.state[7], 1.0);
        assert_eq!(d.observation.instruction, "");

        // CHW [3, 2, 2]: channel c holds value c*10 + pixel.
        let images = codec::map(vec![
            (
                "cam_high",
                u8_image(&[3, 2, 2], |i| (i / 4 * 10 + i % 4) as u8),
            ),
            ("cam_left_wrist", u8_image(&[2, 2, 3], |_| 5)),
            ("cam_right_wrist", u8_image(&[2, 2, 3], |_| 6)),
        ]);
        let frame = codec::encode(&codec::map(vec![
            ("images", images),
            ("state", f64_array(&[0.0; 8])),
            ("prompt", Value::from("fold")),
        ]));
        let d = decode_observation(&frame, &Preset::Aloha.mapping(), &info()).unwrap();
        // The model has two cameras: the third key is ignored.
        assert_eq!(d.observation.images.len(), 2);
        let Pixels::Rgb8 { data, .. } = &d.observation.images[0].pixels else {
            panic!()
        };
        // HWC pixel 1 = (c0: 1, c1: 11, c2: 21).
        assert_eq!(&data[3..6], &[1, 11, 21]);
    }

    #[test]
    fn bad_observations_name_the_key() {
        let m = Preset::Libero.mapping();
        let e = decode_observation(b"\x92\x01", &m, &info()).unwrap_err();
        assert_eq!(e.field, "frame");
        let e = decode_observation(&codec::encode(&Value::from(3)), &m, &info()).unwrap_err();
        assert_eq!(e.field, "observation");
        let no_image = codec::encode(&codec::map(vec![(
            "observation/state",
            f64_array(&[0.0; 8]),
        )]));
        // The observation's own rules are the engine's, naming the openpi keys.
        let rule = |frame: &[u8]| {
            let d = decode_observation(frame, &m, &info()).expect("decodes");
            match crate::engine::Observation::new(d.observation, &info(), &d.names) {
                Err(crate::engine::EngineError::InvalidInput { field, rule }) => (field, rule),
                other => panic!("{other:?}"),
            }
        };
        let (field, r) = rule(&no_image);
        assert_eq!(field, "observation (images)");
        assert!(r.contains("at least one image"), "{r}");
        let short_state = codec::encode(&codec::map(vec![
            ("observation/image", u8_image(&[2, 2, 3], |_| 0)),
            ("observation/state", f64_array(&[0.0; 3])),
        ]));
        assert_eq!(rule(&short_state).0, "observation/state");
        let bad_shape = codec::encode(&codec::map(vec![
            ("observation/image", u8_image(&[2, 2, 4], |_| 0)),
            ("observation/state", f64_array(&[0.0; 8])),
        ]));
        let e = decode_observation(&bad_shape, &m, &info()).unwrap_err();
        assert_eq!(e.field, "observation/image");
        let nan = codec::encode(&codec::map(vec![
            ("observation/image", u8_image(&[2, 2, 3], |_| 0)),
            ("observation/state", f64_array(&[f64::NAN; 8])),
        ]));
        assert_eq!(rule(&nan).0, "observation/state[0]");
        let unknown = codec::encode(&codec::map(vec![
            ("observation/image", u8_image(&[2, 2, 3], |_| 0)),
            ("observation/state", f64_array(&[0.0; 8])),
        ]));
        let o = OpenpiOptions {
            cameras: vec![("observation/image".into(), "top".into())],
            ..OpenpiOptions::default()
        };
        let d = decode_observation(&unknown, &o.mapping(), &info()).unwrap();
        match crate::engine::Observation::new(d.observation, &info(), &d.names) {
            Err(crate::engine::EngineError::InvalidInput { field, rule }) => {
                assert_eq!(field, "observation/image");
                assert!(rule.contains("unknown camera \"top\""), "{rule}");
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn frames_past_the_contracts_limits_are_refused_before_decoding() {
        let m = Preset::Libero.mapping();
        let limits = frame_limits(&m, &info());
        assert_eq!(limits.max_elements, 16 * 28 + 4 * info().policy.state_dim);
        // The state as a plain list of 10 000 small ints.
        let big = codec::encode(&codec::map(vec![
            ("observation/image", u8_image(&[2, 2, 3], |_| 0)),
            (
                "observation/state",
                Value::Array((0..10_000).map(|i| Value::from(i % 100)).collect()),
            ),
        ]));
        let e = decode_observation(&big, &m, &info()).unwrap_err();
        assert_eq!(e.field, "frame");
        assert!(
            e.rule
                .contains(&format!("at most {} msgpack elements", limits.max_elements)),
            "{e}"
        );
        // A state nested 9 deep.
        let deep = (0..9).fold(Value::from(0.5), |v, _| Value::Array(vec![v]));
        let frame = codec::encode(&codec::map(vec![
            ("observation/image", u8_image(&[2, 2, 3], |_| 0)),
            ("observation/state", deep),
        ]));
        let e = decode_observation(&frame, &m, &info()).unwrap_err();
        assert!(e.rule.contains("at most 8 levels deep"), "{e}");
        // A plain-list state of state_dim numbers still decodes.
        let plain = codec::encode(&codec::map(vec![
            ("observation/image", u8_image(&[2, 2, 3], |_| 0)),
            (
                "observation/state",
                Value::Array(
                    (0..info().policy.state_dim)
                        .map(|_| Value::F64(0.1))
                        .collect(),
                ),
            ),
        ]));
        decode_observation(&plain, &m, &info()).unwrap();
    }
}
