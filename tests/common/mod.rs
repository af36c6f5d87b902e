//! Helpers shared by the integration tests: the LeRobot golden fixtures.
#![allow(dead_code)]

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};

pub mod serve;
use vla_attc::model::{Pixels, RawImage, RawObservation};

pub fn fixture_dir(kind: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/lerobot")
        .join(kind)
}

/// The golden tensors and metadata of one fixture.
pub struct Golden {
    pub t: HashMap<String, Tensor>,
    pub meta: serde_json::Value,
}

impl Golden {
    pub fn load(kind: &str) -> Self {
        let dir = fixture_dir(kind);
        let t = candle_core::safetensors::load(dir.join("golden_io.safetensors"), &Device::Cpu)
            .unwrap();
        let meta: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("golden_meta.json")).unwrap())
                .unwrap();
        Golden { t, meta }
    }

    pub fn get(&self, key: &str) -> &Tensor {
        self.t
            .get(key)
            .unwrap_or_else(|| panic!("golden key {key}"))
    }

    /// Row `b` of a golden tensor, flattened to f32.
    pub fn row_f32(&self, key: &str, b: usize) -> Vec<f32> {
        self.get(key)
            .get(b)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    }

    pub fn row_i64(&self, key: &str, b: usize) -> Vec<i64> {
        self.get(key)
            .get(b)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<i64>()
            .unwrap()
    }

    /// Batch row `b` as a client would send it: uint8 HWC images, raw state, the task.
    pub fn observation(&self, b: usize) -> RawObservation {
        let mut images = Vec::new();
        for cam in self.meta["cameras"]["present"].as_array().unwrap() {
            let key = cam.as_str().unwrap();
            let chw = self.row_f32(&format!("in.{key}"), b);
            let (h, w) = (224usize, 224usize);
            let mut data = vec![0u8; h * w * 3];
            for c in 0..3 {
                for y in 0..h {
                    for x in 0..w {
                        data[(y * w + x) * 3 + c] =
                            (chw[(c * h + y) * w + x] * 255.0).round() as u8;
                    }
                }
            }
            images.push(RawImage {
                camera: key.strip_prefix("observation.images.").unwrap().to_string(),
                pixels: Pixels::Rgb8 {
                    height: h as u32,
                    width: w as u32,
                    data,
                },
            });
        }
        RawObservation {
            images,
            state: self.row_f32("in.state_raw", b),
            instruction: self.meta["tasks"][b].as_str().unwrap().to_string(),
            token_ids: vec![],
        }
    }
}

pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "length mismatch");
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}
