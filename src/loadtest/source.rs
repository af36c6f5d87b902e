//! The observations simulated robots send: synthetic ones shaped by the server's
//! `GetInfo`, or frames of a LeRobot dataset mapped onto the model's cameras and state.

use std::path::Path;

use anyhow::Context as _;

use crate::dataset::{Dataset, FeatureMap};
use crate::domain::{Pixels, RawObservation};
use crate::proto as pb;

/// A fixed set of observations, cycled through by every robot from its own offset.
#[derive(Debug, Clone)]
pub struct Source {
    /// `synthetic` or the dataset directory.
    pub name: String,
    observations: Vec<pb::Observation>,
}

/// Distinct synthetic observations.
const SYNTHETIC_VARIANTS: usize = 8;

impl Source {
    /// Patterned RGB8 images at the model's image size for every camera, a smooth state,
    /// and `instruction`.
    pub fn synthetic(info: &pb::ModelInfo, instruction: &str) -> Source {
        let side = info.image_size.clamp(1, 4096);
        let observations = (0..SYNTHETIC_VARIANTS)
            .map(|k| pb::Observation {
                images: info
                    .cameras
                    .iter()
                    .enumerate()
                    .map(|(c, camera)| pb::Image {
                        camera: camera.clone(),
                        height: side,
                        width: side,
                        pixels: Some(pb::image::Pixels::Rgb8(
                            (0..side as usize * side as usize * 3)
                                .map(|i| ((i * 7 + c * 31 + k * 13 + i / 3000) % 256) as u8)
                                .collect(),
                        )),
                    })
                    .collect(),
                state: (0..info.state_dim)
                    .map(|i| (0.3 * i as f32 + 0.5 * k as f32).sin())
                    .collect(),
                instruction: instruction.to_string(),
                token_ids: vec![],
            })
            .collect();
        Source {
            name: "synthetic".into(),
            observations,
        }
    }

    /// Up to `max_frames` frames spread evenly over the dataset in `dir`, each camera of
    /// the model fed by the feature `renames` name (default `observation.images.<camera>`),
    /// images as stored (PNG/JPEG; video frames decoded through ffmpeg), the state from
    /// the state feature and the frame's task as the instruction (blocking: file reads).
    pub fn dataset(
        dir: &Path,
        renames: &[String],
        max_frames: usize,
        info: &pb::ModelInfo,
    ) -> anyhow::Result<Source> {
        let map = FeatureMap::parse(renames).context("bad --rename")?;
        let ds = Dataset::open_with(dir, map)
            .with_context(|| format!("cannot open the dataset {}", dir.display()))?;
        anyhow::ensure!(
            !ds.is_empty(),
            "the dataset {} has no frames",
            dir.display()
        );
        anyhow::ensure!(
            ds.state_dim() == info.state_dim as usize,
            "the dataset's state feature `{}` has {} values per frame, the model's state_dim is {} (pick another with --rename FEATURE=state)",
            ds.feature_map().state,
            ds.state_dim(),
            info.state_dim
        );
        let cameras = ds
            .feature_map()
            .resolve_cameras(&info.cameras, &ds.image_features())?;
        let n = max_frames.clamp(1, ds.len());
        let observations = (0..n)
            .map(|k| ds.observation(k * ds.len() / n, &cameras).map(to_proto))
            .collect::<crate::dataset::Result<Vec<_>>>()
            .with_context(|| format!("cannot read frames of {}", dir.display()))?;
        Ok(Source {
            name: dir.display().to_string(),
            observations,
        })
    }

    pub fn len(&self) -> usize {
        self.observations.len()
    }

    pub fn is_empty(&self) -> bool {
        self.observations.is_empty()
    }

    /// The observation robot `robot` sends at its step `step`: robots start spread over
    /// the set and walk through it in order.
    pub fn observation(&self, robot: usize, robots: usize, step: u64) -> pb::Observation {
        let n = self.observations.len();
        let offset = robot * n / robots.max(1);
        self.observations[(offset + step as usize) % n].clone()
    }
}

/// A domain observation as the proto message a client sends.
pub fn to_proto(obs: RawObservation) -> pb::Observation {
    pb::Observation {
        images: obs
            .images
            .into_iter()
            .map(|img| match img.pixels {
                Pixels::Encoded(bytes) => pb::Image {
                    camera: img.camera,
                    height: 0,
                    width: 0,
                    pixels: Some(pb::image::Pixels::Encoded(bytes)),
                },
                Pixels::Rgb8 {
                    height,
                    width,
                    data,
                } => pb::Image {
                    camera: img.camera,
                    height,
                    width,
                    pixels: Some(pb::image::Pixels::Rgb8(data)),
                },
            })
            .collect(),
        state: obs.state,
        instruction: obs.instruction,
        token_ids: obs.token_ids,
    }
}
