//! The data files: the scalar columns of every row (index, episode, frame index,
//! timestamp, task, state, action), read once at open.

use std::path::{Path, PathBuf};

use super::columns;
use super::error::{DatasetError, Result};
use super::feature_map::FeatureMap;
use super::meta::{invalid, Episode};

pub(super) struct Row {
    pub(super) file: usize,
    pub(super) row: usize,
    pub(super) index: usize,
    pub(super) episode: i64,
    pub(super) frame_index: usize,
    pub(super) timestamp: f64,
    pub(super) task_index: Option<i64>,
    /// Position of its episode in `Dataset::episodes`.
    pub(super) ep: usize,
}
pub(super) fn parquet_files_under(dir: &Path) -> Result<Vec<PathBuf>> {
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
/// The scalar columns of every data row, in global-index order.
pub(super) struct Data {
    pub(super) rows: Vec<Row>,
    /// Flattened `[rows * state_dim]`.
    pub(super) state: Vec<f32>,
    /// Flattened `[rows * action_dim]`.
    pub(super) action: Vec<f32>,
}

/// What [`read`] needs of the dataset being opened.
pub(super) struct Layout<'a> {
    pub(super) root: &'a Path,
    pub(super) data_files: &'a [PathBuf],
    pub(super) map: &'a FeatureMap,
    pub(super) state_dim: usize,
    pub(super) action_dim: usize,
    pub(super) episodes: &'a [Episode],
}

/// Reads the rows of `layout.data_files` and checks them against the episodes.
pub(super) fn read(layout: &Layout<'_>) -> Result<Data> {
    let Layout {
        root,
        data_files,
        map,
        state_dim,
        action_dim,
        episodes,
    } = *layout;
    let state_key = map.state.clone();
    let action_key = map.action.clone();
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
    for (fi, path) in data_files.iter().enumerate() {
        let b = columns::read(path, Some(&wanted), None)?;
        let n: usize = b.iter().map(|b| b.num_rows()).sum();
        let ints = |name: &str| columns::scalars_i64(path, name, &columns::column(path, &b, name)?);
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
            (&state_key, state_dim, &mut state),
            (&action_key, action_dim, &mut action),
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
                path: data_files[rows[i].file].clone(),
                column: "index".into(),
                msg: format!(
                    "the global indices are not 0..{} (found {} at position {pos})",
                    rows.len(),
                    rows[i].index
                ),
            });
        }
    }
    let (sd, ad) = (state_dim, action_dim);
    let mut data = Data {
        rows: Vec::with_capacity(rows.len()),
        state: Vec::with_capacity(state.len()),
        action: Vec::with_capacity(action.len()),
    };
    let mut rows: Vec<Option<Row>> = rows.into_iter().map(Some).collect();
    for &i in &order {
        data.state.extend_from_slice(&state[i * sd..(i + 1) * sd]);
        data.action.extend_from_slice(&action[i * ad..(i + 1) * ad]);
        data.rows.extend(rows[i].take());
    }
    // Every episode's range must lie inside the data, agree with its length and hold
    // only its own frames; every frame must lie in an episode.
    let meta = root.join("meta/episodes");
    for (p, e) in episodes.iter().enumerate() {
        if e.dataset_to_index < e.dataset_from_index
            || e.dataset_to_index - e.dataset_from_index != e.length
            || e.dataset_to_index > data.rows.len()
        {
            return Err(invalid(
                &meta,
                format!(
                    "episode {}: range {}..{} (length {}) does not fit the {} data frames",
                    e.episode_index,
                    e.dataset_from_index,
                    e.dataset_to_index,
                    e.length,
                    data.rows.len()
                ),
            ));
        }
        for i in e.dataset_from_index..e.dataset_to_index {
            let row = &mut data.rows[i];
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
    if let Some(r) = data.rows.iter().find(|r| r.ep == usize::MAX) {
        return Err(invalid(
            &meta,
            format!(
                "frame {} (episode {}) is in no episode's range",
                r.index, r.episode
            ),
        ));
    }
    Ok(data)
}
