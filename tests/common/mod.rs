//! Helpers shared by the integration tests: the LeRobot golden fixtures.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use candle_core::Tensor;

pub mod http;
pub mod msgpack;
pub mod serve;
use vla_attc::model::RawObservation;

/// The integration tests that share these helpers run on mimalloc (a dev-dependency): the
/// same behaviour, about half the time of glibc's malloc for the model-heavy tests (their
/// activations are not page-faulted in again at every layer; `src/lib.rs`). The server's
/// default allocator stays glibc's; with `--features mimalloc` the library declares it.
#[cfg(not(feature = "mimalloc"))]
#[global_allocator]
static ALLOC: mimalloc::MiMalloc = mimalloc::MiMalloc;

pub fn fixture_dir(kind: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/lerobot")
        .join(kind)
}

/// The golden tensors and metadata of one fixture (the library's reader; a missing key
/// or file panics the test).
pub struct Golden(pub vla_attc::jobs::parity::Golden);

impl Golden {
    pub fn load(kind: &str) -> Self {
        Golden(vla_attc::jobs::parity::Golden::load(&fixture_dir(kind)).unwrap())
    }

    pub fn get(&self, key: &str) -> &Tensor {
        self.0.get(key).unwrap()
    }

    /// Row `b` of a golden tensor, flattened to f32.
    pub fn row_f32(&self, key: &str, b: usize) -> Vec<f32> {
        self.0.row_f32(key, b).unwrap()
    }

    pub fn row_i64(&self, key: &str, b: usize) -> Vec<i64> {
        self.0.row_i64(key, b).unwrap()
    }

    /// Batch row `b` as a client would send it: uint8 HWC images, raw state, the task.
    pub fn observation(&self, b: usize) -> RawObservation {
        self.0.observation(b).unwrap()
    }
}

pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "length mismatch");
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// Runs a `vla-attc` command line with stderr piped (not a terminal, so the bar is
/// hidden) and a progress line per unit of work (`VLA_ATTC_PROGRESS_EVERY=0`); asserts it
/// succeeded and logged `"{job}: k/{n} ("` for every k in 1..=n and an ETA; returns its
/// (stdout, stderr).
pub fn progress_lines(cmd: &mut std::process::Command, job: &str, n: usize) -> (String, String) {
    let out = cmd
        .env("VLA_ATTC_PROGRESS_EVERY", "0")
        .env_remove("VLA_ATTC_PROGRESS")
        .stderr(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{stderr}");
    for k in 1..=n {
        assert!(
            stderr.contains(&format!("{job}: {k}/{n} (")),
            "no {job} progress line {k}/{n}:\n{stderr}"
        );
    }
    assert!(stderr.contains("eta "), "{stderr}");
    (String::from_utf8_lossy(&out.stdout).into_owned(), stderr)
}
