//! The openpi front end: a websocket endpoint speaking the protocol of openpi's
//! `WebsocketPolicyServer`, so robots running `openpi-client` (`WebsocketClientPolicy`)
//! can use this server unchanged.
//!
//! Protocol: on connect one binary msgpack frame of metadata; then lockstep, one binary
//! msgpack-numpy observation in, one msgpack response out (`actions` `[H, action_dim]`
//! `<f4`, `policy_timing`, `server_timing`, `deliberation`). An error is a text frame
//! with the message and the connection stays usable. `GET /healthz` on the same port.
//!
//! Invariants: like `api`, this is a front end over [`crate::engine::Engine`]:
//! it decodes and validates into [`RawObservation`] + [`ActOptions`] (every rule names the
//! openpi key) and calls `Engine::act` through the same queue as gRPC. A frame's structure
//! is checked before it is built ([`codec::check`] with [`frame_limits`]); decoding runs on
//! the blocking pool and inference in a spawned task, so the socket keeps answering pings
//! while the model works.

pub mod codec;
pub mod server;

use std::collections::HashMap;

use rmpv::Value;

use crate::domain::{Pixels, RawImage, RawObservation};
use crate::engine::fields::{plain_name, rtc_part};
use crate::engine::{
    ChunkInput, ClutchMode, ClutchOptions, EngineInfo, Field, FieldNames, RtcOptions, RtcSchedule,
    Selector,
};
use codec::{err, CodecError};

/// Observation layouts of openpi's example environments.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Preset {
    /// `observation/image`, `observation/wrist_image`, `observation/state`, `prompt`.
    #[default]
    Libero,
    /// `observation/exterior_image_1_left`, `observation/wrist_image_left`,
    /// `observation/joint_position` + `observation/gripper_position`, `prompt`.
    Droid,
    /// `images/{cam_high,cam_left_wrist,cam_right_wrist}` (CHW), `state`, `prompt`.
    Aloha,
    /// LeRobot's own keys, as its async-inference client and SO-100 / SO-101 robots send
    /// them: `observation.images.<camera>` for each of the checkpoint's cameras by name,
    /// `observation.state`, `task`.
    Lerobot,
}

impl std::str::FromStr for Preset {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "libero" => Ok(Preset::Libero),
            "droid" => Ok(Preset::Droid),
            "aloha" => Ok(Preset::Aloha),
            "lerobot" => Ok(Preset::Lerobot),
            other => Err(format!(
                "unknown openpi preset `{other}` (expected libero, droid, aloha or lerobot)"
            )),
        }
    }
}

impl Preset {
    pub fn as_str(&self) -> &'static str {
        match self {
            Preset::Libero => "libero",
            Preset::Droid => "droid",
            Preset::Aloha => "aloha",
            Preset::Lerobot => "lerobot",
        }
    }

    /// The preset's key mapping (cameras map to the checkpoint's cameras in order).
    pub fn mapping(&self) -> Mapping {
        let s = |v: &[&str]| v.iter().map(|k| k.to_string()).collect::<Vec<_>>();
        let (cameras, state) = match self {
            Preset::Libero => (
                s(&["observation/image", "observation/wrist_image"]),
                s(&["observation/state"]),
            ),
            Preset::Droid => (
                s(&[
                    "observation/exterior_image_1_left",
                    "observation/wrist_image_left",
                ]),
                s(&["observation/joint_position", "observation/gripper_position"]),
            ),
            Preset::Aloha => (
                s(&[
                    "images/cam_high",
                    "images/cam_left_wrist",
                    "images/cam_right_wrist",
                ]),
                s(&["state"]),
            ),
            Preset::Lerobot => {
                return Mapping {
                    cameras: Vec::new(),
                    camera_prefix: Some("observation.images.".into()),
                    state: s(&["observation.state"]),
                    prompt: "task".into(),
                }
            }
        };
        Mapping {
            cameras: cameras.into_iter().map(|k| (k, None)).collect(),
            camera_prefix: None,
            state,
            prompt: "prompt".into(),
        }
    }
}

/// Which openpi observation keys feed the checkpoint's cameras, state and prompt. A key
/// is looked up as a flat key first (`observation/image`), then as a path through nested
/// maps split at `/` (`images` -> `cam_high`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Mapping {
    /// `(openpi key, checkpoint camera)`; `None` = the checkpoint's camera at the same
    /// position (keys past the checkpoint's camera count are ignored).
    pub cameras: Vec<(String, Option<String>)>,
    /// With a prefix, every checkpoint camera `c` is read from the key `{prefix}{c}` too
    /// (after `cameras`).
    pub camera_prefix: Option<String>,
    /// Keys whose values are concatenated, in order, into the state.
    pub state: Vec<String>,
    pub prompt: String,
}

impl Mapping {
    /// `(openpi key, checkpoint camera)` for a checkpoint with `cameras` (config order).
    pub fn camera_keys(&self, cameras: &[String]) -> Vec<(String, String)> {
        let mut out: Vec<(String, String)> = self
            .cameras
            .iter()
            .enumerate()
            .filter_map(|(i, (key, camera))| {
                let camera = camera.clone().or_else(|| cameras.get(i).cloned())?;
                Some((key.clone(), camera))
            })
            .collect();
        if let Some(prefix) = &self.camera_prefix {
            out.extend(cameras.iter().map(|c| (format!("{prefix}{c}"), c.clone())));
        }
        out
    }
}

/// How the openpi endpoint maps observations and what clutch a connection gets.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct OpenpiOptions {
    pub preset: Preset,
    /// Replaces the preset's cameras when non-empty: `(openpi key, checkpoint camera)`.
    pub cameras: Vec<(String, String)>,
    /// Replaces the preset's state keys when non-empty.
    pub state: Vec<String>,
    /// Replaces the preset's prompt key.
    pub prompt: Option<String>,
}

impl OpenpiOptions {
    /// The preset with the overrides applied.
    pub fn mapping(&self) -> Mapping {
        let mut m = self.preset.mapping();
        if !self.cameras.is_empty() {
            m.cameras = self
                .cameras
                .iter()
                .map(|(k, c)| (k.clone(), Some(c.clone())))
                .collect();
        }
        if !self.state.is_empty() {
            m.state = self.state.clone();
        }
        if let Some(p) = &self.prompt {
            m.prompt = p.clone();
        }
        m
    }
}

/// Parses `KEY=CAMERA` (for `--openpi-camera`).
pub fn parse_camera_override(s: &str) -> Result<(String, String), String> {
    match s.split_once('=') {
        Some((k, c)) if !k.is_empty() && !c.is_empty() => Ok((k.to_string(), c.to_string())),
        _ => Err(format!("expected OPENPI_KEY=CAMERA, got `{s}`")),
    }
}

/// The clutch a connection asked for in its query string (`?mode=auto&percentile=80`),
/// parsed but not yet validated: the engine's [`Clutch::new`] does that, naming the query
/// keys ([`OpenpiNames`]). Without `mode` the server's default clutch applies.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ConnClutch {
    pub options: ClutchOptions,
    pub seed: Option<u64>,
}

impl ConnClutch {
    /// Parses `mode`, `threshold`, `percentile`, `num_candidates`, `num_steps`,
    /// `selector`, `symmetric` and `seed` from a query string's pairs; unknown keys are an
    /// error (a typo would otherwise silently run the default).
    pub fn from_query(query: &HashMap<String, String>) -> Result<Self, String> {
        let mut c = ConnClutch::default();
        let o = &mut c.options;
        for (k, v) in query {
            let bad = |rule: &str| format!("query {k}={v}: {rule}");
            let number = || v.parse::<f32>().map_err(|_| bad("must be a number"));
            let integer = || v.parse::<usize>().map_err(|_| bad("must be an integer"));
            match k.as_str() {
                "mode" => {
                    o.mode = Some(match v.to_ascii_lowercase().as_str() {
                        "auto" => ClutchMode::Auto,
                        "never" => ClutchMode::Never,
                        "always" => ClutchMode::Always,
                        _ => return Err(bad("must be auto, never or always")),
                    })
                }
                "threshold" => o.threshold = Some(number()?),
                "percentile" => o.percentile = Some(number()?),
                "num_candidates" => o.num_candidates = integer()?,
                "num_steps" => o.num_steps = integer()?,
                "selector" => {
                    o.selector = match v.to_ascii_lowercase().as_str() {
                        "default" => Selector::Default,
                        "critic" => Selector::Critic,
                        "medoid" => Selector::Medoid,
                        _ => return Err(bad("must be default, critic or medoid")),
                    }
                }
                "symmetric" => {
                    o.symmetric = match v.as_str() {
                        "true" | "1" => true,
                        "false" | "0" => false,
                        _ => return Err(bad("must be true or false")),
                    }
                }
                "seed" => c.seed = Some(v.parse().map_err(|_| bad("must be an integer"))?),
                _ => {
                    return Err(format!(
                        "unknown query key `{k}` (known: mode, threshold, percentile, \
                         num_candidates, num_steps, selector, symmetric, seed)"
                    ))
                }
            }
        }
        Ok(c)
    }
}

/// How openpi clients see field names: clutch settings are query keys, observation parts
/// the keys that fed them.
#[derive(Debug, Clone, Default)]
pub struct OpenpiNames {
    /// The key of each image of the observation, in its order.
    pub image_keys: Vec<String>,
    /// The state keys, joined with ` + `.
    pub state: String,
    pub prompt: String,
}

impl FieldNames for OpenpiNames {
    fn name(&self, field: Field) -> String {
        match field {
            Field::Images => "observation (images)".into(),
            Field::Image { index, .. } => self
                .image_keys
                .get(index)
                .cloned()
                .unwrap_or_else(|| format!("image {index}")),
            Field::State => self.state.clone(),
            Field::StateValue(i) => format!("{}[{i}]", self.state),
            Field::Instruction => self.prompt.clone(),
            Field::Threshold
            | Field::Percentile
            | Field::NumCandidates
            | Field::NumSteps
            | Field::Selector => format!("query {}", plain_name(field)),
            Field::Rtc(part) => format!("{RTC_KEY}/{}", rtc_part(part)),
            other => plain_name(other),
        }
    }
}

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

/// The observation keys of real-time chunking, under `rtc/` (flat `"rtc/prev_chunk"` or a
/// nested `{"rtc": {"prev_chunk": ...}}`); any of them turns RTC on for the step
/// (`docs/RTC.md#openpi`).
pub const RTC_KEY: &str = "rtc";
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

    #[test]
    fn overrides_replace_the_preset_and_query_sets_the_clutch() {
        let o = OpenpiOptions {
            preset: Preset::Libero,
            cameras: vec![("top".into(), "left_wrist_0_rgb".into())],
            state: vec!["qpos".into()],
            prompt: Some("task".into()),
        };
        let m = o.mapping();
        assert_eq!(
            m.cameras,
            vec![("top".into(), Some("left_wrist_0_rgb".into()))]
        );
        assert_eq!(m.state, vec!["qpos".to_string()]);
        assert_eq!(m.prompt, "task");
        assert_eq!(
            parse_camera_override("a/b=cam").unwrap(),
            ("a/b".into(), "cam".into())
        );
        assert!(parse_camera_override("nope").is_err());

        let q: HashMap<String, String> = [
            ("mode", "always"),
            ("percentile", "80"),
            ("num_candidates", "8"),
            ("seed", "3"),
        ]
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
        let c = ConnClutch::from_query(&q).unwrap();
        assert_eq!(c.options.mode, Some(ClutchMode::Always));
        assert_eq!(c.options.percentile, Some(80.0));
        assert_eq!(c.options.num_candidates, 8);
        assert_eq!(c.seed, Some(3));
        assert_eq!(
            ConnClutch::from_query(&HashMap::new())
                .unwrap()
                .options
                .mode,
            None
        );
        for bad in [("mode", "sometimes"), ("num_candidates", "x"), ("x", "1")] {
            let q = HashMap::from([(bad.0.to_string(), bad.1.to_string())]);
            assert!(ConnClutch::from_query(&q).is_err(), "{bad:?}");
        }
        // Range rules are the engine's, naming the query key.
        let names = OpenpiNames::default();
        assert_eq!(names.name(Field::NumCandidates), "query num_candidates");
    }
}
