//! The critic trained on curated pairs of the tiny LeRobot fixtures, on CPU: held-out
//! pairwise accuracy far above chance (cross-noise pairs included), tournaments over
//! independently drawn candidates won by a good one, the loss falls, the query tokens get
//! a gradient through the frozen VLM and move, the base model is untouched, a resumed run
//! continues from its checkpoint's step with the same optimizer state, the paper's
//! ablations train and load everywhere, and progress lines on a piped stderr.

mod common;

use std::path::{Path, PathBuf};

use vla_attc::engine::{
    ActRequest, Caller, ClutchMode, ClutchOptions, CriticSource, Engine, EngineConfig, NoiseSpec,
    PlainNames, Selector,
};
use vla_attc::jobs::curate::{self, CurateOptions};
use vla_attc::jobs::train::{self, latest_checkpoint, EvalOptions, Split, TrainOptions};
use vla_attc::jobs::Interrupt;
use vla_attc::model::critic::{Ablation, CriticConfig};
use vla_attc::model::{LoadOptions, Policy};

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/lerobot")
        .join(name)
}

/// Curated pairs of `frames` frames of the fixture dataset.
async fn curate_into(out: PathBuf, frames: usize, cross_noises: usize) -> PathBuf {
    curate::run(
        &CurateOptions {
            model: fixture("tiny_pi0"),
            tokenizer: None,
            placement: Default::default(),
            dataset: fixture("tiny_dataset"),
            renames: vec![],
            out: out.clone(),
            frames: Some(frames),
            mixture: curate::DEFAULT_MIXTURE.to_vec(),
            seed: 0,
            shard_frames: 8,
            cross_noises,
        },
        &Interrupt::default(),
    )
    .await
    .unwrap();
    out
}

/// The paper's same-noise pairs of 24 frames (192 pairs).
async fn pairs(dir: &Path) -> PathBuf {
    curate_into(dir.join("pairs"), 24, 0).await
}

/// A few frames with cross-noise pairs, for the quick tests.
async fn small_pairs(dir: &Path) -> PathBuf {
    curate_into(dir.join("small_pairs"), 8, 1).await
}

fn options(pairs: &Path, out: &Path, steps: usize) -> TrainOptions {
    TrainOptions {
        d_model: 32,
        steps,
        batch_size: 16,
        lr: 2e-3,
        min_lr: 1e-4,
        warmup: 20,
        checkpoint_every: 20,
        eval_every: 0,
        holdout: 0.25,
        ..TrainOptions::new(fixture("tiny_pi0"), pairs.to_path_buf(), out.to_path_buf())
    }
}

fn tensors(path: &Path) -> std::collections::HashMap<String, Vec<f32>> {
    candle_core::safetensors::load(path, &candle_core::Device::Cpu)
        .unwrap()
        .into_iter()
        .filter(|(_, t)| t.dtype() == candle_core::DType::F32)
        .map(|(k, t)| (k, t.flatten_all().unwrap().to_vec1::<f32>().unwrap()))
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn training_lifts_heldout_accuracy_and_moves_the_queries() {
    let dir = tempfile::tempdir().unwrap();
    let pairs = pairs(dir.path()).await;
    let out = dir.path().join("critic");
    let base_before = std::fs::read(fixture("tiny_pi0").join("model.safetensors")).unwrap();
    let o = options(&pairs, &out, 120);
    let s = tokio::task::spawn_blocking(move || train::run(&o, &Interrupt::default()))
        .await
        .unwrap()
        .unwrap();
    eprintln!(
        "held-out accuracy {:.3} -> {:.3} ({:?}), loss {:.4} -> {:.4}, max query grad {:.3e}, moved {:.3e}, {:.1} pairs/s",
        s.heldout_before.accuracy, s.heldout.accuracy, s.heldout.by_type, s.loss_first, s.loss_last,
        s.query_grad_norm_max, s.query_change, s.pairs_per_second
    );
    assert_eq!(s.steps, 120);
    assert!(s.frames_heldout >= 1 && s.pairs_heldout >= 8, "{s:?}");
    assert!(
        s.heldout.accuracy >= 0.8,
        "held-out pairwise accuracy {} (was {} before training)",
        s.heldout.accuracy,
        s.heldout_before.accuracy
    );
    assert!(
        s.loss_last < 0.5 * s.loss_first,
        "loss {} -> {}",
        s.loss_first,
        s.loss_last
    );
    assert!(s.query_grad_norm_max > 0.0, "the queries got no gradient");
    assert!(s.query_change > 0.0, "the queries did not move");
    // The base model is frozen: its file is untouched (training never writes it).
    assert_eq!(
        std::fs::read(fixture("tiny_pi0").join("model.safetensors")).unwrap(),
        base_before
    );
    // A critic directory serve can load, with a checkpoint at the last step.
    assert!(out.join("config.json").exists() && out.join("model.safetensors").exists());
    assert_eq!(latest_checkpoint(&out).unwrap().0, 120);
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["steps"], 120);

    // The split is recorded beside the critic, for eval-critic and eval-clutch.
    let split = Split::load(&out).unwrap().unwrap();
    assert_eq!(split.heldout_frames.len(), s.frames_heldout);
    assert_eq!(split.train_frames.len(), s.frames_train);

    // eval-critic scores the held-out frames only (the split covers these pairs): the
    // paper's pair types, each far above chance.
    let o = EvalOptions {
        tournaments: 4,
        ..EvalOptions::new(fixture("tiny_pi0"), out.clone(), pairs.clone())
    };
    let e = tokio::task::spawn_blocking(move || train::evaluate_critic(&o))
        .await
        .unwrap()
        .unwrap();
    eprintln!("eval-critic: {e:?}");
    assert_eq!(e.split, "heldout");
    assert_eq!(
        (e.frames, e.pairs.pairs),
        (s.frames_heldout, s.pairs_heldout)
    );
    assert!(
        (e.pairs.accuracy - s.heldout.accuracy).abs() < 1e-9,
        "{e:?}"
    );
    assert_eq!(e.pairs.by_type.len(), 2);
    assert!(e.pairs.cross_noise.is_none());
    assert_eq!(
        e.tournament_good_rate,
        e.tournament_good_wins as f64 / e.tournaments as f64
    );
    let first = pairs_manifest_first_mixture(&pairs);
    assert_eq!(
        (e.good_steps, e.bad_steps, e.symmetric),
        (first.0, first.1, false)
    );
    // The premise: on this checkpoint the good steps' chunk is nearer a 100-step solution
    // of the same noise than the bad steps' one (measured: 0.091 vs 0.102 at 10:3).
    let p = &e.premise;
    assert_eq!(p.reference_steps, 100);
    assert!(p.frames >= 1 && p.frames <= s.frames_heldout, "{p:?}");
    assert!(
        p.good_distance > 0.0 && p.good_distance < p.bad_distance,
        "{p:?}"
    );
    assert!(
        (p.ratio - p.good_distance / p.bad_distance).abs() < 1e-12,
        "{p:?}"
    );
    // Other candidate steps and symmetric judging are taken and recorded; the pairs'
    // scores do not depend on them.
    let o = EvalOptions {
        tournaments: 2,
        steps: Some((4, 1)),
        symmetric: true,
        ..EvalOptions::new(fixture("tiny_pi0"), out.clone(), pairs.clone())
    };
    let e2 = tokio::task::spawn_blocking(move || train::evaluate_critic(&o))
        .await
        .unwrap()
        .unwrap();
    assert_eq!((e2.good_steps, e2.bad_steps, e2.symmetric), (4, 1, true));
    assert_eq!(e2.pairs, e.pairs);
    assert_ne!(e2.premise.good_distance, e.premise.good_distance);
}

fn pairs_manifest_first_mixture(pairs: &Path) -> (usize, usize) {
    curate::Manifest::load(pairs).unwrap().mixture[0]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn resume_continues_from_the_checkpoint_with_its_optimizer_state() {
    let dir = tempfile::tempdir().unwrap();
    let pairs = pairs(dir.path()).await;
    // Straight: 40 steps. Split: 20 steps (checkpoint at 20), then --resume to 40.
    let straight = dir.path().join("straight");
    let split = dir.path().join("split");
    let o = options(&pairs, &straight, 40);
    tokio::task::spawn_blocking(move || train::run(&o, &Interrupt::default()).unwrap())
        .await
        .unwrap();
    let o = options(&pairs, &split, 20);
    tokio::task::spawn_blocking(move || train::run(&o, &Interrupt::default()).unwrap())
        .await
        .unwrap();
    let at_50 = tensors(&split.join("checkpoints/step-0000020/optimizer.safetensors"));
    let straight_50 = tensors(&straight.join("checkpoints/step-0000020/optimizer.safetensors"));
    assert_eq!(at_50, straight_50, "the first 20 steps are the same run");
    let mut o = options(&pairs, &split, 40);
    o.resume = true;
    let s = tokio::task::spawn_blocking(move || train::run(&o, &Interrupt::default()).unwrap())
        .await
        .unwrap();
    assert_eq!(s.resumed_from, Some(20));
    assert_eq!(s.steps, 40);
    let a = tensors(&straight.join("model.safetensors"));
    let b = tensors(&split.join("model.safetensors"));
    assert_eq!(a.keys().len(), b.keys().len());
    for (k, va) in &a {
        let vb = &b[k];
        let diff = va
            .iter()
            .zip(vb)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max);
        assert!(diff <= 1e-5, "{k}: resumed run differs by {diff}");
    }
    // Without a checkpoint there is nothing to resume.
    let mut o = options(&pairs, &dir.path().join("empty"), 10);
    o.resume = true;
    let e = train::run(&o, &Interrupt::default()).unwrap_err();
    assert!(format!("{e:#}").contains("no checkpoint"), "{e:#}");
}

/// The paper's RAC ablations: each trains, is recorded in the critic's config.json (its
/// file holds only the tensors it uses), and loads in eval-critic and in the engine's
/// tournament; a resumed run refuses another --ablate.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ablated_critics_train_record_their_ablation_and_load_everywhere() {
    let dir = tempfile::tempdir().unwrap();
    let pairs = small_pairs(dir.path()).await;
    let full_dir = dir.path().join("full");
    let mut o = options(&pairs, &full_dir, 6);
    o.checkpoint_every = 0;
    let full = tokio::task::spawn_blocking(move || train::run(&o, &Interrupt::default()))
        .await
        .unwrap()
        .unwrap();
    assert!(full.ablate.is_empty());
    let text = std::fs::read_to_string(full_dir.join("config.json")).unwrap();
    assert!(
        !text.contains("ablate"),
        "a full critic's config is as before: {text}"
    );
    let all = tensors(&full_dir.join("model.safetensors"));
    for ablate in [
        vec![Ablation::Gate],
        vec![Ablation::ActionDiff],
        vec![Ablation::Queries],
        vec![Ablation::Queries, Ablation::Gate, Ablation::ActionDiff],
    ] {
        let out = dir
            .path()
            .join(format!("ablate-{}", ablate.len() * 10 + ablate[0] as usize));
        let mut o = options(&pairs, &out, 6);
        o.checkpoint_every = 3;
        o.ablate = ablate.clone();
        let s = tokio::task::spawn_blocking(move || train::run(&o, &Interrupt::default()))
            .await
            .unwrap()
            .unwrap();
        let mut want = ablate.clone();
        want.sort();
        assert_eq!(s.ablate, want);
        let cfg: CriticConfig =
            serde_json::from_str(&std::fs::read_to_string(out.join("config.json")).unwrap())
                .unwrap();
        assert_eq!(cfg.ablate, want);
        let t = tensors(&out.join("model.safetensors"));
        let has = |k: &str| t.contains_key(k);
        let queries = !want.contains(&Ablation::Queries);
        assert_eq!(has("queries"), queries);
        assert_eq!(has("layers.0.query_attn.q.weight"), queries);
        assert_eq!(
            has("layers.0.gate"),
            queries && !want.contains(&Ablation::Gate)
        );
        assert_eq!(
            has("input.diff.fc1.weight"),
            !want.contains(&Ablation::ActionDiff)
        );
        assert!(
            t.len() < all.len(),
            "{} tensors, full has {}",
            t.len(),
            all.len()
        );
        if queries {
            assert!(s.query_change > 0.0, "{ablate:?}: the queries did not move");
        } else {
            assert_eq!((s.query_grad_norm_max, s.query_change), (0.0, 0.0));
        }
        if want == [Ablation::Gate] {
            // No gate at 0: the queries get a gradient from the first step on.
            assert!(s.query_grad_norm_max > 0.0);
        }

        // eval-critic loads it ...
        let e = {
            let o = EvalOptions {
                tournaments: 2,
                candidates: 4,
                ..EvalOptions::new(fixture("tiny_pi0"), out.clone(), pairs.clone())
            };
            tokio::task::spawn_blocking(move || train::evaluate_critic(&o))
                .await
                .unwrap()
                .unwrap()
        };
        assert_eq!((e.split, e.tournaments), ("heldout", 2));
        // ... and so does serve --critic, whose tournament runs on it.
        let critic = out.clone();
        let engine = Engine::start(
            EngineConfig {
                critic: Some(CriticSource::Dir(critic)),
                ..EngineConfig::default()
            },
            || Policy::load(&fixture("tiny_pi0"), &LoadOptions::default()),
        )
        .await
        .unwrap();
        let ds = vla_attc::dataset::Dataset::open(fixture("tiny_dataset")).unwrap();
        let cameras = ds
            .feature_map()
            .resolve_cameras(&engine.info().policy.cameras, &ds.image_features())
            .unwrap();
        let clutch = ClutchOptions {
            num_candidates: 4,
            selector: Selector::Critic,
            ..ClutchOptions::mode(ClutchMode::Always)
        };
        let req = ActRequest::new(
            ds.observation(3, &cameras).unwrap(),
            clutch,
            NoiseSpec::Seed(1),
            false,
            &engine,
            &PlainNames,
        )
        .unwrap();
        let acted = engine.act(req, &Caller::default()).await.unwrap();
        assert_eq!(
            (acted.deliberation.rounds, acted.deliberation.comparisons),
            (2, 3)
        );

        // Resuming with another --ablate is refused, naming it.
        let mut o = options(&pairs, &out, 9);
        o.resume = true;
        let e = train::run(&o, &Interrupt::default()).unwrap_err();
        assert!(format!("{e:#}").contains("--ablate"), "{e:#}");
    }
}

/// With stderr not a terminal, `train-critic` logs progress lines with the step, loss,
/// rate and ETA (the bar is hidden there); `--steps` is an alias of `--train-steps`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn train_critic_logs_progress_lines_when_stderr_is_piped() {
    let dir = tempfile::tempdir().unwrap();
    let pairs = small_pairs(dir.path()).await;
    let (stdout, stderr) = common::progress_lines(
        std::process::Command::new(env!("CARGO_BIN_EXE_vla-attc"))
            .args(["train-critic", "--model"])
            .arg(fixture("tiny_pi0"))
            .arg("--pairs")
            .arg(&pairs)
            .arg("--out")
            .arg(dir.path().join("critic"))
            .args(["--steps", "4", "--d-model", "32", "--batch-size", "8"])
            .args([
                "--warmup",
                "2",
                "--eval-every",
                "0",
                "--checkpoint-every",
                "0",
            ]),
        "train",
        4,
    );
    assert!(
        stderr.contains(", loss ") && stderr.contains("/s, elapsed "),
        "{stderr}"
    );
    let summary: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    assert_eq!(summary["steps"], 4);
}
