//! Which dataset features feed a checkpoint's cameras, state and action.

use super::error::{DatasetError, Result};

const IMAGE_PREFIX: &str = "observation.images.";

/// Dataset feature names for a checkpoint. By default `observation.images.<cam>` feeds camera
/// `<cam>`, `observation.state` the state and `action` the action; renames
/// (`dataset_key=checkpoint_name`) change that, and `none=camera` says the dataset has no
/// feature for a checkpoint camera (it is absent from every frame, as a robot may leave a
/// camera out). LeRobot's `empty_camera_<i>` features (SmolVLA's `empty_cameras`) are absent
/// by construction.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FeatureMap {
    /// (dataset feature, checkpoint camera) renames.
    pub cameras: Vec<(String, String)>,
    /// Checkpoint cameras no dataset feature feeds (`none=camera`).
    pub absent: Vec<String>,
    pub state: String,
    pub action: String,
}

impl Default for FeatureMap {
    fn default() -> Self {
        FeatureMap {
            cameras: Vec::new(),
            absent: Vec::new(),
            state: "observation.state".into(),
            action: "action".into(),
        }
    }
}

/// The short camera name: `observation.images.top` and `top` both give `top`.
pub fn short_camera(name: &str) -> &str {
    name.strip_prefix(IMAGE_PREFIX).unwrap_or(name)
}

impl FeatureMap {
    /// Parses renames like `observation.images.top=base_0_rgb`. A target of `state` or
    /// `action` (`observation.joints=state`) picks the state or action feature.
    pub fn parse<S: AsRef<str>>(renames: &[S]) -> Result<FeatureMap> {
        let mut map = FeatureMap::default();
        for spec in renames {
            let spec = spec.as_ref();
            let bad = |msg: &str| DatasetError::FeatureMapSpec {
                spec: spec.to_string(),
                msg: msg.to_string(),
            };
            let (from, to) = spec
                .split_once('=')
                .ok_or_else(|| bad("expected `dataset_key=checkpoint_name`"))?;
            let (from, to) = (from.trim(), to.trim());
            if from.is_empty() || to.is_empty() {
                return Err(bad("both sides of `=` must be non-empty"));
            }
            match to {
                "state" | "observation.state" => map.state = from.to_string(),
                "action" => map.action = from.to_string(),
                cam => {
                    let cam = short_camera(cam).to_string();
                    if map.cameras.iter().any(|(_, c)| *c == cam) || map.absent.contains(&cam) {
                        return Err(bad("this camera is already mapped"));
                    }
                    if from == "none" {
                        map.absent.push(cam);
                    } else {
                        map.cameras.push((from.to_string(), cam));
                    }
                }
            }
        }
        Ok(map)
    }

    /// The dataset feature that feeds checkpoint camera `camera` (short or full name).
    pub fn dataset_key_for(&self, camera: &str) -> String {
        let cam = short_camera(camera);
        self.cameras
            .iter()
            .find(|(_, c)| c == cam)
            .map(|(k, _)| k.clone())
            .unwrap_or_else(|| format!("{IMAGE_PREFIX}{cam}"))
    }

    /// Resolves every checkpoint camera that is not absent to a dataset image feature, in
    /// the checkpoint's order: `(dataset feature, short camera name)`. `image_features` are
    /// the dataset's image/video feature names. Errors name the first camera without a
    /// feature.
    pub fn resolve_cameras<S: AsRef<str>>(
        &self,
        checkpoint_cameras: &[S],
        image_features: &[String],
    ) -> Result<Vec<(String, String)>> {
        checkpoint_cameras
            .iter()
            .map(|c| short_camera(c.as_ref()).to_string())
            .filter(|cam| !self.absent.contains(cam) && !cam.starts_with("empty_camera_"))
            .map(|cam| {
                let key = self.dataset_key_for(&cam);
                if image_features.contains(&key) {
                    Ok((key, cam))
                } else {
                    Err(DatasetError::MissingCamera {
                        camera: cam,
                        feature: key,
                        available: image_features.join(", "),
                    })
                }
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_maps_by_suffix() {
        let m = FeatureMap::default();
        assert_eq!(
            m.dataset_key_for("base_0_rgb"),
            "observation.images.base_0_rgb"
        );
        assert_eq!(
            m.dataset_key_for("observation.images.base_0_rgb"),
            "observation.images.base_0_rgb"
        );
        assert_eq!(m.state, "observation.state");
        assert_eq!(m.action, "action");
    }

    // A camera the dataset lacks (`none=`) and LeRobot's empty cameras are left out of the
    // resolved list; any other unmapped camera is still an error naming it.
    #[test]
    fn absent_cameras_are_skipped_and_others_still_required() {
        let m = FeatureMap::parse(&["none=wrist"]).unwrap();
        let features = vec!["observation.images.top".to_string()];
        let got = m
            .resolve_cameras(&["top", "wrist", "empty_camera_0"], &features)
            .unwrap();
        assert_eq!(got, vec![("observation.images.top".into(), "top".into())]);
        let e = m.resolve_cameras(&["top", "side"], &features).unwrap_err();
        assert!(e.to_string().contains("side"), "{e}");
        assert!(FeatureMap::parse(&["none=wrist", "observation.images.x=wrist"]).is_err());
    }

    #[test]
    fn renames_parse_and_resolve() {
        let m = FeatureMap::parse(&[
            "observation.images.top=base_0_rgb",
            "observation.joints=state",
            "act=action",
        ])
        .unwrap();
        assert_eq!(m.state, "observation.joints");
        assert_eq!(m.action, "act");
        let feats = vec![
            "observation.images.top".to_string(),
            "observation.images.left_wrist_0_rgb".to_string(),
        ];
        let r = m
            .resolve_cameras(
                &["observation.images.base_0_rgb", "left_wrist_0_rgb"],
                &feats,
            )
            .unwrap();
        assert_eq!(
            r,
            vec![
                (
                    "observation.images.top".to_string(),
                    "base_0_rgb".to_string()
                ),
                (
                    "observation.images.left_wrist_0_rgb".to_string(),
                    "left_wrist_0_rgb".to_string()
                ),
            ]
        );
    }

    #[test]
    fn missing_camera_names_it() {
        let m = FeatureMap::default();
        let e = m
            .resolve_cameras(
                &["right_wrist_0_rgb"],
                &["observation.images.top".to_string()],
            )
            .unwrap_err();
        let s = e.to_string();
        assert!(s.contains("right_wrist_0_rgb"), "{s}");
        assert!(s.contains("observation.images.top"), "{s}");
    }

    #[test]
    fn bad_specs_are_refused() {
        for spec in ["noequals", "=cam", "key=", ""] {
            let e = FeatureMap::parse(&[spec]).unwrap_err();
            assert_eq!(e.kind(), "feature_map_spec", "{spec}");
        }
        assert!(FeatureMap::parse(&["a=cam", "b=cam"]).is_err());
    }
}
