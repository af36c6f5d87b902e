//! Which openpi observation keys feed the checkpoint's cameras, state and prompt: the
//! presets of openpi's example environments and the operator's overrides.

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

/// The observation keys of real-time chunking, under `rtc/` (flat `"rtc/prev_chunk"` or a
/// nested `{"rtc": {"prev_chunk": ...}}`); any of them turns RTC on for the step
/// (`docs/RTC.md#openpi`).
pub const RTC_KEY: &str = "rtc";
