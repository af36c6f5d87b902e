//! The dataset reader's error type. Every variant names the file, feature or frame at fault.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("invalid JSON in {path}: {source}")]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("cannot read parquet file {path}: {msg}")]
    Parquet { path: PathBuf, msg: String },
    #[error("invalid dataset file {path}: {msg}")]
    Invalid { path: PathBuf, msg: String },
    #[error(
        "{path}: codebase_version \"{version}\" is not supported (this reader reads LeRobot \"v3.0\")"
    )]
    UnsupportedVersion { path: PathBuf, version: String },
    #[error("feature `{feature}` is not in the dataset (it has: {available})")]
    MissingFeature { feature: String, available: String },
    #[error("{path}: column `{column}`: {msg}")]
    Column {
        path: PathBuf,
        column: String,
        msg: String,
    },
    #[error("frame {index} is out of range (the dataset has {len} frames)")]
    FrameOutOfRange { index: usize, len: usize },
    #[error("frame {frame}, feature `{feature}`: {msg}")]
    Image {
        feature: String,
        frame: usize,
        msg: String,
    },
    #[error(
        "feature `{feature}` is a video and decoding it needs the `ffmpeg` binary, which was not found on PATH"
    )]
    FfmpegMissing { feature: String },
    #[error("frame {frame}, video feature `{feature}` ({path}): {msg}")]
    Video {
        feature: String,
        frame: usize,
        path: PathBuf,
        msg: String,
    },
    #[error("feature map `{spec}`: {msg}")]
    FeatureMapSpec { spec: String, msg: String },
    #[error("the checkpoint needs camera `{camera}`, but no dataset feature maps to it (expected `{feature}`; image features here: {available})")]
    MissingCamera {
        camera: String,
        feature: String,
        available: String,
    },
}

pub type Result<T> = std::result::Result<T, DatasetError>;

impl DatasetError {
    /// A short stable label for logs.
    pub fn kind(&self) -> &'static str {
        match self {
            DatasetError::Io { .. } => "io",
            DatasetError::Json { .. } => "json",
            DatasetError::Parquet { .. } => "parquet",
            DatasetError::Invalid { .. } => "invalid",
            DatasetError::UnsupportedVersion { .. } => "unsupported_version",
            DatasetError::MissingFeature { .. } => "missing_feature",
            DatasetError::Column { .. } => "column",
            DatasetError::FrameOutOfRange { .. } => "frame_out_of_range",
            DatasetError::Image { .. } => "image",
            DatasetError::FfmpegMissing { .. } => "ffmpeg_missing",
            DatasetError::Video { .. } => "video",
            DatasetError::FeatureMapSpec { .. } => "feature_map_spec",
            DatasetError::MissingCamera { .. } => "missing_camera",
        }
    }
}
