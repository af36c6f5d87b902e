//! `calibrate` on the LeRobot fixtures: the file `serve --calibration` loads, with the
//! uncertainty AUTO would compute for each frame (checked through the Sample path, which
//! draws the same first two noise rows), deterministic for a seed, and a clear error for a
//! dataset that does not fit the model.

mod common;

use std::path::PathBuf;

use vla_attc::dataset::{Dataset, FeatureMap};
use vla_attc::engine::{
    Caller, ContextId, Engine, EngineConfig, NoiseSpec, PlainNames, PrefillRequest, SampleRequest,
};
use vla_attc::jobs::calibrate::{self, spread, CalibrateOptions};
use vla_attc::jobs::Interrupt;
use vla_attc::method::calibration::Calibration;
use vla_attc::model::{LoadOptions, Policy};

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/lerobot")
        .join(name)
}

fn options(out: PathBuf, frames: usize, seed: u64) -> CalibrateOptions {
    CalibrateOptions {
        model: fixture("tiny_pi0"),
        tokenizer: None,
        placement: Default::default(),
        dataset: fixture("tiny_dataset"),
        renames: vec![],
        out,
        frames: Some(frames),
        steps: Some(4),
        seed,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn calibrate_writes_the_percentiles_of_the_clutch_uncertainty() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("cal.json");
    let summary = calibrate::run(&options(out.clone(), 9, 7), &Interrupt::default())
        .await
        .unwrap();
    assert_eq!(summary.frames, 9);
    assert!(!summary.interrupted);
    let cal = Calibration::load(&out).unwrap();
    assert_eq!(cal.num_observations, 9);
    assert_eq!(cal.steps, 4);
    assert_eq!(cal.percentiles.len(), 101);
    assert!(cal.model.contains("sha256:"), "{}", cal.model);

    // The same uncertainties through another path: prefill, then Sample two chunks with
    // the frame's seed (the clutch's two draws are the first two rows of that noise).
    let path = fixture("tiny_pi0");
    let engine = Engine::start(EngineConfig::default(), move || {
        Policy::load(&path, &LoadOptions::default())
    })
    .await
    .unwrap();
    let ds = Dataset::open_with(fixture("tiny_dataset"), FeatureMap::default()).unwrap();
    let cameras = ds
        .feature_map()
        .resolve_cameras(&engine.info().policy.cameras, &ds.image_features())
        .unwrap();
    let caller = Caller::default();
    let mut values = Vec::new();
    for (k, i) in spread(ds.len(), Some(9)).into_iter().enumerate() {
        let obs = ds.observation(i, &cameras).unwrap();
        let req = PrefillRequest::new(obs, engine.info(), &PlainNames).unwrap();
        let ctx = engine.prefill(req, &caller).await.unwrap();
        let noise = NoiseSpec::Seed(7 + k as u64);
        let req = SampleRequest::new(
            ctx.context_id.clone(),
            2,
            4,
            noise,
            engine.info(),
            &PlainNames,
        )
        .unwrap();
        let s = engine.sample(req, &caller).await.unwrap();
        values.push(s.uncertainty);
        let id = ContextId::new(ctx.context_id, &PlainNames).unwrap();
        engine.release(&id, &caller).await.unwrap();
    }
    let want = Calibration::from_samples(&values, 4, cal.model.clone()).unwrap();
    assert_eq!(cal.percentiles, want.percentiles);
    assert_eq!(summary.p80, want.threshold_at(80.0));

    // Deterministic for a seed; another seed gives other values.
    let again = dir.path().join("again.json");
    calibrate::run(&options(again.clone(), 9, 7), &Interrupt::default())
        .await
        .unwrap();
    assert_eq!(std::fs::read(&out).unwrap(), std::fs::read(&again).unwrap());
    let other = dir.path().join("other.json");
    calibrate::run(&options(other.clone(), 9, 8), &Interrupt::default())
        .await
        .unwrap();
    assert_ne!(
        Calibration::load(&other).unwrap().percentiles,
        cal.percentiles
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_interrupted_calibration_writes_nothing_and_a_bad_mapping_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let stop = Interrupt::default();
    stop.trigger();
    let e = calibrate::run(&options(dir.path().join("c.json"), 5, 0), &stop)
        .await
        .unwrap_err();
    assert!(format!("{e:#}").contains("nothing written"), "{e:#}");
    assert!(!dir.path().join("c.json").exists());

    let mut opts = options(dir.path().join("c.json"), 5, 0);
    opts.renames = vec!["observation.images.nope=base_0_rgb".into()];
    let e = calibrate::run(&opts, &Interrupt::default())
        .await
        .unwrap_err();
    let msg = format!("{e:#}");
    assert!(
        msg.contains("observation.images.nope") && msg.contains("base_0_rgb"),
        "{msg}"
    );
}

/// With stderr not a terminal, `calibrate` logs progress lines (the bar is hidden there).
#[test]
fn calibrate_logs_progress_lines_when_stderr_is_piped() {
    let dir = tempfile::tempdir().unwrap();
    let (_, stderr) = common::progress_lines(
        std::process::Command::new(env!("CARGO_BIN_EXE_vla-attc"))
            .args(["calibrate", "--model"])
            .arg(fixture("tiny_pi0"))
            .arg("--dataset")
            .arg(fixture("tiny_dataset"))
            .arg("--out")
            .arg(dir.path().join("cal.json"))
            .args(["--frames", "4", "--steps", "2"]),
        "calibrate",
        4,
    );
    assert!(stderr.contains("/s, elapsed "), "{stderr}");
}
