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
pub mod error;
pub mod feature_map;
pub mod video;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Deserialize;

pub use crate::domain::Pixels;
pub use error::{DatasetError, Result};
pub use feature_map::FeatureMap;

use columns::ImageCell;

/// A feature as `meta/info.json` declares it.
#[derive(Debug, Clone, Deserialize)]
pub struct FeatureSpec {
    pub dtype: String,
    #[serde(default)]
    pub shape: Vec<usize>,
    #[serde(default)]
    pub names: Option<serde_json::Value>,
}

impl FeatureSpec {
    pub fn is_image(&self) -> bool {
        self.dtype == "image"
    }
    pub fn is_video(&self) -> bool {
        self.dtype == "video"
    }

    /// (height, width) of an image/video feature, from `shape` read with `names`
    /// (HWC unless the names say `channels` comes first).
    pub fn height_width(&self) -> Option<(u32, u32)> {
        if self.shape.len() != 3 {
            return None;
        }
        let names: Vec<String> = match &self.names {
            Some(serde_json::Value::Array(a)) => a
                .iter()
                .filter_map(|v| v.as_str().map(str::to_string))
                .collect(),
            _ => Vec::new(),
        };
        let pos = |n: &str| names.iter().position(|x| x == n);
        let (h, w) = match (pos("height"), pos("width")) {
            (Some(h), Some(w)) => (self.shape[h], self.shape[w]),
            _ if names.first().map(String::as_str) == Some("channels") => {
                (self.shape[1], self.shape[2])
            }
            _ => (self.shape[0], self.shape[1]),
        };
        Some((u32::try_from(h).ok()?, u32::try_from(w).ok()?))
    }
}

/// `meta/info.json`, the fields this reader uses.
#[derive(Debug, Clone, Deserialize)]
pub struct Info {
    pub codebase_version: String,
    pub fps: f64,
    /// In file order.
    #[serde(deserialize_with = "ordered_features")]
    pub features: Vec<(String, FeatureSpec)>,
    #[serde(default)]
    pub total_episodes: Option<usize>,
    #[serde(default)]
    pub total_frames: Option<usize>,
    #[serde(default)]
    pub chunks_size: Option<usize>,
    pub data_path: String,
    #[serde(default)]
    pub video_path: Option<String>,
    #[serde(default)]
    pub robot_type: Option<String>,
}

fn ordered_features<'de, D: serde::Deserializer<'de>>(
    d: D,
) -> std::result::Result<Vec<(String, FeatureSpec)>, D::Error> {
    // serde_json keeps a map's order only with `preserve_order`; read the entries one by one.
    struct V;
    impl<'de> serde::de::Visitor<'de> for V {
        type Value = Vec<(String, FeatureSpec)>;
        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            f.write_str("a map of features")
        }
        fn visit_map<A: serde::de::MapAccess<'de>>(
            self,
            mut m: A,
        ) -> std::result::Result<Self::Value, A::Error> {
            let mut out = Vec::new();
            while let Some(kv) = m.next_entry::<String, FeatureSpec>()? {
                out.push(kv);
            }
            Ok(out)
        }
    }
    d.deserialize_map(V)
}

/// One episode from `meta/episodes/*/*.parquet`.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    pub episode_index: i64,
    pub length: usize,
    pub tasks: Vec<String>,
    /// Global frame indices `[from, to)`.
    pub dataset_from_index: usize,
    pub dataset_to_index: usize,
    data_file: Option<(i64, i64)>,
    /// Per video feature: (chunk, file, from_timestamp).
    videos: BTreeMap<String, (i64, i64, f64)>,
}

/// Per-feature statistics from `meta/stats.json`, each flattened (e.g. `mean`, `std`,
/// `min`, `max`, `q01`, `q99`).
pub type FeatureStats = BTreeMap<String, Vec<f64>>;

/// One frame.
#[derive(Debug, Clone)]
pub struct Frame {
    /// Global frame index (the `index` column).
    pub index: usize,
    pub episode: i64,
    pub index_in_episode: usize,
    pub timestamp: f64,
    pub task: String,
    pub state: Vec<f32>,
    pub action: Vec<f32>,
    /// (feature name, pixels) for every image/video feature, in `info.json` order: decoded
    /// HWC RGB8 (`Pixels::Rgb8`) or, from [`Dataset::frame_encoded`], the stored PNG/JPEG.
    pub images: Vec<(String, Pixels)>,
}

struct Row {
    file: usize,
    row: usize,
    index: usize,
    episode: i64,
    frame_index: usize,
    timestamp: f64,
    task_index: Option<i64>,
    /// Position of its episode in `Dataset::episodes`.
    ep: usize,
}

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

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    serde_json::from_str(&text).map_err(|source| DatasetError::Json {
        path: path.to_path_buf(),
        source,
    })
}

fn invalid(path: &Path, msg: impl Into<String>) -> DatasetError {
    DatasetError::Invalid {
        path: path.to_path_buf(),
        msg: msg.into(),
    }
}

/// Fills a Python-style template such as `data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet`.
/// Supports `{name}` and `{name:0Nd}`.
pub fn format_template(
    template: &str,
    values: &[(&str, String)],
) -> std::result::Result<String, String> {
    let mut out = String::new();
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let close = rest[open..]
            .find('}')
            .ok_or_else(|| format!("unclosed `{{` in template `{template}`"))?
            + open;
        let field = &rest[open + 1..close];
        let (name, fmt) = field.split_once(':').unwrap_or((field, ""));
        let value = values
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, v)| v.as_str())
            .ok_or_else(|| format!("unknown field `{name}` in template `{template}`"))?;
        if fmt.is_empty() {
            out.push_str(value);
        } else {
            let width: usize = fmt
                .strip_prefix('0')
                .and_then(|f| f.strip_suffix('d'))
                .and_then(|w| w.parse().ok())
                .ok_or_else(|| format!("unsupported format `{fmt}` in template `{template}`"))?;
            let (sign, digits) = match value.strip_prefix('-') {
                Some(d) => ("-", d),
                None => ("", value),
            };
            out.push_str(sign);
            for _ in digits.len() + sign.len()..width {
                out.push('0');
            }
            out.push_str(digits);
        }
        rest = &rest[close + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

fn parquet_files_under(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let entries = std::fs::read_dir(&d).map_err(|source| DatasetError::Io {
            path: d.clone(),
            source,
        })?;
        for e in entries {
            let e = e.map_err(|source| DatasetError::Io {
                path: d.clone(),
                source,
            })?;
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|x| x == "parquet") {
                out.push(p);
            }
        }
    }
    out.sort();
    Ok(out)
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

        let mut ds = Dataset {
            root,
            info,
            stats,
            tasks,
            episodes,
            data_files,
            rows: Vec::new(),
            state: Vec::new(),
            state_dim,
            action: Vec::new(),
            action_dim,
            map,
            ffmpeg_search_path: None,
        };
        ds.read_data()?;
        Ok(ds)
    }

    fn read_data(&mut self) -> Result<()> {
        let state_key = self.map.state.clone();
        let action_key = self.map.action.clone();
        let wanted = [
            "index",
            "episode_index",
            "frame_index",
            "timestamp",
            "task_index",
            state_key.as_str(),
            action_key.as_str(),
        ];
        let mut rows = Vec::new();
        let mut state = Vec::new();
        let mut action = Vec::new();
        for (fi, path) in self.data_files.iter().enumerate() {
            let b = columns::read(path, Some(&wanted), None)?;
            let n: usize = b.iter().map(|b| b.num_rows()).sum();
            let ints =
                |name: &str| columns::scalars_i64(path, name, &columns::column(path, &b, name)?);
            let index = ints("index")?;
            let episode = ints("episode_index")?;
            let frame_index = ints("frame_index")?;
            let timestamp =
                columns::scalars_f64(path, "timestamp", &columns::column(path, &b, "timestamp")?)?;
            let task_index = if columns::has_column(&b, "task_index") {
                Some(ints("task_index")?)
            } else {
                None
            };
            for (key, dim, out) in [
                (&state_key, self.state_dim, &mut state),
                (&action_key, self.action_dim, &mut action),
            ] {
                let lists = columns::lists_f64(path, key, &columns::column(path, &b, key)?)?;
                for (r, l) in lists.iter().enumerate() {
                    if l.len() != dim {
                        return Err(DatasetError::Column {
                            path: path.clone(),
                            column: key.clone(),
                            msg: format!("row {r} has {} values, info.json says {dim}", l.len()),
                        });
                    }
                    out.extend(l.iter().map(|&v| v as f32));
                }
            }
            for r in 0..n {
                let nonneg = |v: i64, col: &str| {
                    usize::try_from(v).map_err(|_| DatasetError::Column {
                        path: path.clone(),
                        column: col.into(),
                        msg: format!("row {r} is negative ({v})"),
                    })
                };
                rows.push(Row {
                    file: fi,
                    row: r,
                    index: nonneg(index[r], "index")?,
                    episode: episode[r],
                    frame_index: nonneg(frame_index[r], "frame_index")?,
                    timestamp: timestamp[r],
                    task_index: task_index.as_ref().map(|t| t[r]),
                    ep: usize::MAX,
                });
            }
        }
        // Rows in global-index order; `index` must then be 0..n.
        let mut order: Vec<usize> = (0..rows.len()).collect();
        order.sort_by_key(|&i| rows[i].index);
        for (pos, &i) in order.iter().enumerate() {
            if rows[i].index != pos {
                return Err(DatasetError::Column {
                    path: self.data_files[rows[i].file].clone(),
                    column: "index".into(),
                    msg: format!(
                        "the global indices are not 0..{} (found {} at position {pos})",
                        rows.len(),
                        rows[i].index
                    ),
                });
            }
        }
        let (sd, ad) = (self.state_dim, self.action_dim);
        let mut sorted_rows = Vec::with_capacity(rows.len());
        let mut rows: Vec<Option<Row>> = rows.into_iter().map(Some).collect();
        for &i in &order {
            self.state.extend_from_slice(&state[i * sd..(i + 1) * sd]);
            self.action.extend_from_slice(&action[i * ad..(i + 1) * ad]);
            sorted_rows.extend(rows[i].take());
        }
        self.rows = sorted_rows;
        // Every episode's range must lie inside the data, agree with its length and hold
        // only its own frames; every frame must lie in an episode.
        let meta = self.root.join("meta/episodes");
        for (p, e) in self.episodes.iter().enumerate() {
            if e.dataset_to_index < e.dataset_from_index
                || e.dataset_to_index - e.dataset_from_index != e.length
                || e.dataset_to_index > self.rows.len()
            {
                return Err(invalid(
                    &meta,
                    format!(
                        "episode {}: range {}..{} (length {}) does not fit the {} data frames",
                        e.episode_index,
                        e.dataset_from_index,
                        e.dataset_to_index,
                        e.length,
                        self.rows.len()
                    ),
                ));
            }
            for i in e.dataset_from_index..e.dataset_to_index {
                let row = &mut self.rows[i];
                if row.episode != e.episode_index {
                    return Err(invalid(
                        &meta,
                        format!(
                            "episode {} spans frame {i}, whose episode_index is {}",
                            e.episode_index, row.episode
                        ),
                    ));
                }
                row.ep = p;
            }
        }
        if let Some(r) = self.rows.iter().find(|r| r.ep == usize::MAX) {
            return Err(invalid(
                &meta,
                format!(
                    "frame {} (episode {}) is in no episode's range",
                    r.index, r.episode
                ),
            ));
        }
        Ok(())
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

    fn check(&self, i: usize) -> Result<()> {
        if i >= self.rows.len() {
            return Err(DatasetError::FrameOutOfRange {
                index: i,
                len: self.rows.len(),
            });
        }
        Ok(())
    }

    /// The episode that holds frame `i`.
    pub fn episode_of(&self, i: usize) -> Result<&Episode> {
        self.check(i)?;
        Ok(&self.episodes[self.rows[i].ep])
    }

    /// Frame `i` with every image decoded to HWC RGB8.
    pub fn frame(&self, i: usize) -> Result<Frame> {
        self.frame_impl(i, true)
    }

    /// Frame `i` with the images as stored (PNG/JPEG bytes); video features are decoded.
    pub fn frame_encoded(&self, i: usize) -> Result<Frame> {
        self.frame_impl(i, false)
    }

    /// Frame `i` without images.
    pub fn frame_no_images(&self, i: usize) -> Result<Frame> {
        self.check(i)?;
        let r = &self.rows[i];
        let ep = self.episode_of(i)?;
        let task = r
            .task_index
            .and_then(|t| self.tasks.get(&t).cloned())
            .or_else(|| ep.tasks.first().cloned())
            .unwrap_or_default();
        Ok(Frame {
            index: r.index,
            episode: r.episode,
            index_in_episode: r.frame_index,
            timestamp: r.timestamp,
            task,
            state: self.state[i * self.state_dim..(i + 1) * self.state_dim].to_vec(),
            action: self.action[i * self.action_dim..(i + 1) * self.action_dim].to_vec(),
            images: Vec::new(),
        })
    }

    fn frame_impl(&self, i: usize, decode: bool) -> Result<Frame> {
        let mut f = self.frame_no_images(i)?;
        for key in self.image_features() {
            let px = self.image(i, &key, decode)?;
            f.images.push((key, px));
        }
        Ok(f)
    }

    /// Frame `i` as a policy observation: each `(feature, camera)` of `cameras` (from
    /// [`FeatureMap::resolve_cameras`]) as stored (PNG/JPEG; video frames decoded), the
    /// raw state and the frame's task as the instruction.
    pub fn observation(
        &self,
        i: usize,
        cameras: &[(String, String)],
    ) -> Result<crate::domain::RawObservation> {
        let frame = self.frame_no_images(i)?;
        let images = cameras
            .iter()
            .map(|(feature, camera)| {
                Ok(crate::domain::RawImage {
                    camera: camera.clone(),
                    pixels: self.image(i, feature, false)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(crate::domain::RawObservation {
            images,
            state: frame.state,
            instruction: frame.task,
            token_ids: Vec::new(),
        })
    }

    /// One image feature of frame `i`: decoded (`Pixels::Rgb8`) or as stored (`Pixels::Encoded`).
    pub fn image(&self, i: usize, feature: &str, decode: bool) -> Result<Pixels> {
        self.check(i)?;
        let spec = self
            .feature(feature)
            .ok_or_else(|| DatasetError::MissingFeature {
                feature: feature.to_string(),
                available: self.image_features().join(", "),
            })?;
        if spec.is_video() {
            return self.video_frame(i, feature, spec);
        }
        if !spec.is_image() {
            return Err(DatasetError::Image {
                feature: feature.into(),
                frame: i,
                msg: format!("dtype is `{}`, not image or video", spec.dtype),
            });
        }
        let r = &self.rows[i];
        let path = &self.data_files[r.file];
        let b = columns::read(path, Some(&[feature]), Some((r.row, 1)))?;
        let col = columns::column(path, &b, feature)?;
        let first = col.first().ok_or_else(|| DatasetError::Column {
            path: path.clone(),
            column: feature.into(),
            msg: format!("row {} is missing", r.row),
        })?;
        let bytes = match columns::image_cell(path, feature, first.as_ref(), 0)? {
            ImageCell::Bytes(b) => b,
            ImageCell::Path(p) => {
                let p = self.root.join(p);
                std::fs::read(&p).map_err(|source| DatasetError::Io { path: p, source })?
            }
        };
        if !decode {
            return Ok(Pixels::Encoded(bytes));
        }
        let img = image::load_from_memory(&bytes).map_err(|e| DatasetError::Image {
            feature: feature.into(),
            frame: i,
            msg: format!("cannot decode the stored image: {e}"),
        })?;
        let rgb = img.to_rgb8();
        Ok(Pixels::Rgb8 {
            height: rgb.height(),
            width: rgb.width(),
            data: rgb.into_raw(),
        })
    }

    fn video_frame(&self, i: usize, feature: &str, spec: &FeatureSpec) -> Result<Pixels> {
        let found = match &self.ffmpeg_search_path {
            Some(p) => video::find_ffmpeg_in(p),
            None => video::find_ffmpeg(),
        };
        let ffmpeg = found.ok_or_else(|| DatasetError::FfmpegMissing {
            feature: feature.to_string(),
        })?;
        self.video_frame_with(&ffmpeg, i, feature, spec)
    }

    fn video_frame_with(
        &self,
        ffmpeg: &Path,
        i: usize,
        feature: &str,
        spec: &FeatureSpec,
    ) -> Result<Pixels> {
        let info_path = self.root.join("meta/info.json");
        let (height, width) = spec.height_width().ok_or_else(|| {
            invalid(
                &info_path,
                format!(
                    "video feature `{feature}` has shape {:?}, expected 3 dims",
                    spec.shape
                ),
            )
        })?;
        let template = self.info.video_path.as_deref().ok_or_else(|| {
            invalid(
                &info_path,
                format!("`{feature}` is a video but `video_path` is null"),
            )
        })?;
        let ep = self.episode_of(i)?;
        let (chunk, file, from_ts) = ep.videos.get(feature).copied().ok_or_else(|| {
            invalid(
                &self.root.join("meta/episodes"),
                format!(
                    "episode {} has no `videos/{feature}/…` columns",
                    ep.episode_index
                ),
            )
        })?;
        let rel = format_template(
            template,
            &[
                ("video_key", feature.to_string()),
                ("chunk_index", chunk.to_string()),
                ("file_index", file.to_string()),
            ],
        )
        .map_err(|m| invalid(&info_path, m))?;
        let data = video::decode_frame(
            ffmpeg,
            feature,
            i,
            &self.root.join(rel),
            from_ts + self.rows[i].timestamp,
            height,
            width,
        )?;
        Ok(Pixels::Rgb8 {
            height,
            width,
            data,
        })
    }

    /// The expert action chunk at frame `i`: actions `i .. i+horizon` of its episode,
    /// flattened `[horizon * action_dim]`, and the pad mask. Past the episode's end the last
    /// action repeats and the step is marked as padding (LeRobot's `action_is_pad`).
    pub fn action_chunk(&self, i: usize, horizon: usize) -> Result<(Vec<f32>, Vec<bool>)> {
        let ep = self.episode_of(i)?;
        let last = ep.dataset_to_index.saturating_sub(1).max(i);
        let d = self.action_dim;
        let mut actions = Vec::with_capacity(horizon * d);
        let mut pad = Vec::with_capacity(horizon);
        for t in i..i + horizon {
            let (src, is_pad) = if t < ep.dataset_to_index {
                (t, false)
            } else {
                (last, true)
            };
            actions.extend_from_slice(&self.action[src * d..(src + 1) * d]);
            pad.push(is_pad);
        }
        Ok((actions, pad))
    }
}

fn read_stats(path: &Path) -> Result<BTreeMap<String, FeatureStats>> {
    let raw: BTreeMap<String, BTreeMap<String, serde_json::Value>> = read_json(path)?;
    fn flatten(v: &serde_json::Value, out: &mut Vec<f64>) -> bool {
        match v {
            serde_json::Value::Number(n) => n.as_f64().map(|x| out.push(x)).is_some(),
            serde_json::Value::Array(a) => a.iter().all(|x| flatten(x, out)),
            _ => false,
        }
    }
    let mut out = BTreeMap::new();
    for (feature, stats) in raw {
        let mut fs = FeatureStats::new();
        for (name, v) in stats {
            let mut vals = Vec::new();
            if !flatten(&v, &mut vals) {
                return Err(invalid(
                    path,
                    format!("`{feature}.{name}` is not a (nested) list of numbers"),
                ));
            }
            fs.insert(name, vals);
        }
        out.insert(feature, fs);
    }
    Ok(out)
}

fn read_tasks(path: &Path) -> Result<BTreeMap<i64, String>> {
    let b = columns::read(path, None, None)?;
    let idx = columns::scalars_i64(
        path,
        "task_index",
        &columns::column(path, &b, "task_index")?,
    )?;
    // pandas writes the task strings as the index: `task` or `__index_level_0__`.
    let names = columns::column_names(path)?;
    let key = ["task", "__index_level_0__"]
        .into_iter()
        .find(|k| names.iter().any(|n| n == k))
        .ok_or_else(|| DatasetError::Column {
            path: path.to_path_buf(),
            column: "task".into(),
            msg: format!("no task-string column (columns: {})", names.join(", ")),
        })?;
    let tasks = columns::strings(path, key, &columns::column(path, &b, key)?)?;
    Ok(idx.into_iter().zip(tasks).collect())
}

fn read_episodes(path: &Path, video_keys: &[String]) -> Result<Vec<Episode>> {
    let b = columns::read(path, None, None)?;
    let ints = |name: &str| columns::scalars_i64(path, name, &columns::column(path, &b, name)?);
    let opt_ints = |name: &str| -> Result<Option<Vec<i64>>> {
        if columns::has_column(&b, name) {
            ints(name).map(Some)
        } else {
            Ok(None)
        }
    };
    let index = ints("episode_index")?;
    let length = ints("length")?;
    let from = ints("dataset_from_index")?;
    let to = ints("dataset_to_index")?;
    let tasks = columns::string_lists(path, "tasks", &columns::column(path, &b, "tasks")?)?;
    let chunk = opt_ints("data/chunk_index")?;
    let file = opt_ints("data/file_index")?;
    // Per video feature: (key, chunk per row, file per row, from_timestamp per row).
    type VideoColumns = (String, Vec<i64>, Vec<i64>, Vec<f64>);
    let mut videos: Vec<VideoColumns> = Vec::new();
    for k in video_keys {
        let c = format!("videos/{k}/chunk_index");
        let f = format!("videos/{k}/file_index");
        let t = format!("videos/{k}/from_timestamp");
        if columns::has_column(&b, &c) {
            videos.push((
                k.clone(),
                ints(&c)?,
                ints(&f)?,
                columns::scalars_f64(path, &t, &columns::column(path, &b, &t)?)?,
            ));
        }
    }
    let nonneg = |v: i64, col: &str| {
        usize::try_from(v).map_err(|_| DatasetError::Column {
            path: path.to_path_buf(),
            column: col.into(),
            msg: format!("negative value {v}"),
        })
    };
    let mut out = Vec::new();
    for r in 0..index.len() {
        out.push(Episode {
            episode_index: index[r],
            length: nonneg(length[r], "length")?,
            tasks: tasks.get(r).cloned().unwrap_or_default(),
            dataset_from_index: nonneg(from[r], "dataset_from_index")?,
            dataset_to_index: nonneg(to[r], "dataset_to_index")?,
            data_file: chunk.as_ref().zip(file.as_ref()).map(|(c, f)| (c[r], f[r])),
            videos: videos
                .iter()
                .map(|(k, c, f, t)| (k.clone(), (c[r], f[r], t[r])))
                .collect(),
        });
    }
    Ok(out)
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
