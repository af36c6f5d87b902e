//! A reader for LeRobot datasets (format v3.0) in a local directory: `meta/info.json`,
//! `meta/stats.json`, `meta/tasks.parquet`, `meta/episodes/*/*.parquet` and the data files
//! named by `info.json`'s `data_path` template. Image features stored in parquet as
//! `{bytes, path}` structs decode with the `image` crate; video features through an
//! installed `ffmpeg` binary.
//!
//! The scalar columns (index, episode, frame index, timestamp, task, state, action) of every
//! data file are read once at [`Dataset::open`]; image cells are read per frame, one row of
//! one column. `model` does not depend on this module.

mod columns;
mod data;
pub mod error;
pub mod feature_map;
mod frames;
mod meta;
pub mod video;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub use crate::domain::Pixels;
pub use error::{DatasetError, Result};
pub use feature_map::FeatureMap;

pub use frames::Frame;
pub use meta::{format_template, Episode, FeatureSpec, FeatureStats, Info};

use data::{parquet_files_under, Layout, Row};
use meta::{invalid, read_episodes, read_json, read_stats, read_tasks};
/// An open LeRobot dataset.
pub struct Dataset {
    root: PathBuf,
    info: Info,
    stats: BTreeMap<String, FeatureStats>,
    tasks: BTreeMap<i64, String>,
    episodes: Vec<Episode>,
    data_files: Vec<PathBuf>,
    rows: Vec<Row>,
    /// Flattened `[len * dim]`.
    state: Vec<f32>,
    state_dim: usize,
    action: Vec<f32>,
    action_dim: usize,
    map: FeatureMap,
    /// Where to look for `ffmpeg` (a `PATH`-style list); `None` = this process's `PATH`.
    ffmpeg_search_path: Option<std::ffi::OsString>,
}
impl Dataset {
    /// Opens the dataset in `dir` with the default [`FeatureMap`].
    pub fn open(dir: impl AsRef<Path>) -> Result<Dataset> {
        Self::open_with(dir, FeatureMap::default())
    }

    /// Opens the dataset in `dir`; `map` names the state and action features.
    pub fn open_with(dir: impl AsRef<Path>, map: FeatureMap) -> Result<Dataset> {
        let root = dir.as_ref().to_path_buf();
        let info_path = root.join("meta/info.json");
        let raw: serde_json::Value = read_json(&info_path)?;
        let version = raw
            .get("codebase_version")
            .and_then(|v| v.as_str())
            .ok_or_else(|| invalid(&info_path, "no `codebase_version`"))?;
        if version != "v3.0" {
            return Err(DatasetError::UnsupportedVersion {
                path: info_path,
                version: version.to_string(),
            });
        }
        let info: Info = serde_json::from_value(raw).map_err(|source| DatasetError::Json {
            path: info_path.clone(),
            source,
        })?;
        let feature_names = || {
            info.features
                .iter()
                .map(|(k, _)| k.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        };
        let dim_of = |name: &str| -> Result<usize> {
            let spec = info
                .features
                .iter()
                .find(|(k, _)| k == name)
                .map(|(_, f)| f)
                .ok_or_else(|| DatasetError::MissingFeature {
                    feature: name.to_string(),
                    available: feature_names(),
                })?;
            Ok(spec.shape.iter().product::<usize>().max(1))
        };
        let state_dim = dim_of(&map.state)?;
        let action_dim = dim_of(&map.action)?;

        let stats_path = root.join("meta/stats.json");
        let stats = if stats_path.is_file() {
            read_stats(&stats_path)?
        } else {
            BTreeMap::new()
        };
        let tasks = read_tasks(&root.join("meta/tasks.parquet"))?;
        let video_keys: Vec<String> = info
            .features
            .iter()
            .filter(|(_, f)| f.is_video())
            .map(|(k, _)| k.clone())
            .collect();
        let mut episodes = Vec::new();
        for p in parquet_files_under(&root.join("meta/episodes"))? {
            episodes.extend(read_episodes(&p, &video_keys)?);
        }
        if episodes.is_empty() {
            return Err(invalid(&root.join("meta/episodes"), "no episode files"));
        }
        episodes.sort_by_key(|e| e.episode_index);

        // Data files: the (chunk, file) pairs the episodes name, through `data_path`.
        let mut pairs: Vec<(i64, i64)> = episodes.iter().filter_map(|e| e.data_file).collect();
        pairs.sort();
        pairs.dedup();
        let data_files: Vec<PathBuf> = if episodes.iter().all(|e| e.data_file.is_some()) {
            pairs
                .iter()
                .map(|(c, f)| {
                    format_template(
                        &info.data_path,
                        &[
                            ("chunk_index", c.to_string()),
                            ("file_index", f.to_string()),
                        ],
                    )
                    .map(|rel| root.join(rel))
                    .map_err(|m| invalid(&info_path, m))
                })
                .collect::<Result<_>>()?
        } else {
            parquet_files_under(&root.join("data"))?
        };

        let data = data::read(&Layout {
            root: &root,
            data_files: &data_files,
            map: &map,
            state_dim,
            action_dim,
            episodes: &episodes,
        })?;
        Ok(Dataset {
            root,
            info,
            stats,
            tasks,
            episodes,
            data_files,
            rows: data.rows,
            state: data.state,
            state_dim,
            action: data.action,
            action_dim,
            map,
            ffmpeg_search_path: None,
        })
    }
    pub fn root(&self) -> &Path {
        &self.root
    }
    pub fn info(&self) -> &Info {
        &self.info
    }
    pub fn fps(&self) -> f64 {
        self.info.fps
    }
    /// Looks for `ffmpeg` in `path` (a `PATH`-style list) instead of this process's `PATH`.
    pub fn set_ffmpeg_search_path(&mut self, path: impl Into<std::ffi::OsString>) {
        self.ffmpeg_search_path = Some(path.into());
    }
    pub fn feature_map(&self) -> &FeatureMap {
        &self.map
    }
    /// The number of frames.
    pub fn len(&self) -> usize {
        self.rows.len()
    }
    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }
    pub fn episodes(&self) -> &[Episode] {
        &self.episodes
    }
    /// Task strings by task index.
    pub fn tasks(&self) -> &BTreeMap<i64, String> {
        &self.tasks
    }
    pub fn stats(&self, feature: &str) -> Option<&FeatureStats> {
        self.stats.get(feature)
    }
    pub fn state_dim(&self) -> usize {
        self.state_dim
    }
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }
    pub fn feature(&self, name: &str) -> Option<&FeatureSpec> {
        self.info
            .features
            .iter()
            .find(|(k, _)| k == name)
            .map(|(_, f)| f)
    }
    /// Image and video feature names, in `info.json` order.
    pub fn image_features(&self) -> Vec<String> {
        self.info
            .features
            .iter()
            .filter(|(_, f)| f.is_image() || f.is_video())
            .map(|(k, _)| k.clone())
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn templates() {
        let v = [
            ("chunk_index", "0".to_string()),
            ("file_index", "12".to_string()),
        ];
        assert_eq!(
            format_template(
                "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                &v
            )
            .unwrap(),
            "data/chunk-000/file-012.parquet"
        );
        assert_eq!(format_template("{file_index}", &v).unwrap(), "12");
        assert!(format_template("{nope}", &v).is_err());
        assert!(format_template("{file_index:x}", &v).is_err());
        assert!(format_template("{file_index", &v).is_err());
    }

    #[test]
    fn height_width_follows_names() {
        let hwc = FeatureSpec {
            dtype: "video".into(),
            shape: vec![480, 640, 3],
            names: Some(serde_json::json!(["height", "width", "channels"])),
        };
        assert_eq!(hwc.height_width(), Some((480, 640)));
        let chw = FeatureSpec {
            dtype: "video".into(),
            shape: vec![3, 480, 640],
            names: Some(serde_json::json!(["channels", "height", "width"])),
        };
        assert_eq!(chw.height_width(), Some((480, 640)));
    }
}
