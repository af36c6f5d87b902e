//! Offline jobs over a checkpoint and a LeRobot dataset (`calibrate`, ...): they drive the
//! [`crate::engine::Engine`] in-process, never the network.
//!
//! Shared here: a Ctrl-C flag (a job stops at the next frame and keeps what it has done),
//! progress (a bar on a terminal, log lines otherwise), and the identity of a base model
//! (directory and a hash of its weights).

pub mod calibrate;
pub mod curate;
pub mod eval_clutch;
pub mod parity;
pub mod progress;
pub mod train;

pub use progress::Progress;

use std::io::Read as _;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::Context as _;
use sha2::{Digest as _, Sha256};

use crate::dataset::{Dataset, FeatureMap};
use crate::engine::{Engine, EngineConfig};
use crate::model::{LoadOptions, Policy, PolicyInfo};

/// A checkpoint served by an in-process engine and a dataset that fits it.
pub struct Opened {
    pub engine: Engine,
    pub info: PolicyInfo,
    pub dataset: Dataset,
    /// `(dataset feature, camera)` for every camera of the model, in its order.
    pub cameras: Vec<(String, String)>,
}

/// Opens the dataset in `dataset` (with `renames`), starts an engine on the checkpoint in
/// `model`, and checks that the dataset has frames and that its state (and, with
/// `need_actions`, its action) feature and cameras fit the model; errors name the feature.
pub async fn open(
    model: &Path,
    load: LoadOptions,
    dataset: &Path,
    renames: &[String],
    need_actions: bool,
) -> anyhow::Result<Opened> {
    open_with(
        model,
        load,
        dataset,
        renames,
        need_actions,
        EngineConfig::default(),
    )
    .await
}

/// [`open`] with an engine configuration (a calibration, a critic).
pub async fn open_with(
    model: &Path,
    load: LoadOptions,
    dataset: &Path,
    renames: &[String],
    need_actions: bool,
    config: EngineConfig,
) -> anyhow::Result<Opened> {
    let map = FeatureMap::parse(renames).context("bad --rename")?;
    let ds = Dataset::open_with(dataset, map)
        .with_context(|| format!("cannot open the dataset {}", dataset.display()))?;
    anyhow::ensure!(
        !ds.is_empty(),
        "the dataset {} has no frames",
        dataset.display()
    );
    let dir = model.to_path_buf();
    let engine = Engine::start(config, move || Policy::load(&dir, &load))
        .await
        .with_context(|| format!("cannot load the model {}", model.display()))?;
    let info = engine.info().policy.clone();
    anyhow::ensure!(
        ds.state_dim() == info.state_dim,
        "the dataset's state feature `{}` has {} values, the model's state_dim is {} (pick \
         another with --rename FEATURE=state)",
        ds.feature_map().state,
        ds.state_dim(),
        info.state_dim
    );
    anyhow::ensure!(
        !need_actions || ds.action_dim() == info.action_dim,
        "the dataset's action feature `{}` has {} values, the model's action_dim is {} (pick \
         another with --rename FEATURE=action)",
        ds.feature_map().action,
        ds.action_dim(),
        info.action_dim
    );
    let cameras = ds
        .feature_map()
        .resolve_cameras(&info.cameras, &ds.image_features())?;
    Ok(Opened {
        engine,
        info,
        dataset: ds,
        cameras,
    })
}

/// Set once Ctrl-C (or SIGTERM) arrives; jobs poll it between units of work.
#[derive(Clone, Default)]
pub struct Interrupt(Arc<AtomicBool>);

impl Interrupt {
    /// A flag set by the first Ctrl-C / SIGTERM (needs a tokio runtime).
    pub fn on_signals() -> Interrupt {
        let flag = Interrupt::default();
        let set = flag.clone();
        tokio::spawn(async move {
            crate::shutdown::signal().await;
            tracing::warn!("interrupted: stopping after the current step and keeping what is done");
            set.trigger();
        });
        flag
    }

    pub fn trigger(&self) {
        self.0.store(true, Ordering::Relaxed);
    }

    pub fn is_set(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }
}

/// A job's progress: a bar on stderr when it is a terminal, else a log line every few
/// seconds (see [`progress`]).
pub fn progress(len: u64, what: &str) -> Progress {
    Progress::new(len, what)
}

/// `sha256:<hex>` of a checkpoint's `model.safetensors`.
pub fn model_hash(dir: &Path) -> std::io::Result<String> {
    let mut file = std::fs::File::open(dir.join("model.safetensors"))?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = file.read(&mut buf)?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
    }
    let digest = hasher.finalize();
    Ok(format!(
        "sha256:{}",
        digest
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect::<String>()
    ))
}
