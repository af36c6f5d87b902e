//! Frames: one row's scalars, its images (decoded from parquet cells or video), the
//! observation a model takes, and expert action chunks with their pad masks.

use super::columns::{self, ImageCell};
use std::path::Path;

use super::error::{DatasetError, Result};
use super::meta::{format_template, invalid, Episode, FeatureSpec};
use super::video;
use super::{Dataset, Pixels};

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
impl Dataset {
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
