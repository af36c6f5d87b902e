//! The dataset's metadata: `meta/info.json` (features, fps, templates), `meta/stats.json`,
//! `meta/tasks.parquet`, `meta/episodes/*/*.parquet`.

use std::collections::BTreeMap;
use std::path::Path;

use serde::Deserialize;

use super::columns;
use super::error::{DatasetError, Result};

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
    pub(super) data_file: Option<(i64, i64)>,
    /// Per video feature: (chunk, file, from_timestamp).
    pub(super) videos: BTreeMap<String, (i64, i64, f64)>,
}

/// Per-feature statistics from `meta/stats.json`, each flattened (e.g. `mean`, `std`,
/// `min`, `max`, `q01`, `q99`).
pub type FeatureStats = BTreeMap<String, Vec<f64>>;
pub(super) fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    serde_json::from_str(&text).map_err(|source| DatasetError::Json {
        path: path.to_path_buf(),
        source,
    })
}

pub(super) fn invalid(path: &Path, msg: impl Into<String>) -> DatasetError {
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
pub(super) fn read_stats(path: &Path) -> Result<BTreeMap<String, FeatureStats>> {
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

pub(super) fn read_tasks(path: &Path) -> Result<BTreeMap<i64, String>> {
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

pub(super) fn read_episodes(path: &Path, video_keys: &[String]) -> Result<Vec<Episode>> {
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
