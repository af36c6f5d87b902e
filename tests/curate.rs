//! `curate` on the LeRobot fixtures: the number of pairs, their labels and mirrored
//! copies, the expert chunk (normalized, padded at the episode's end), the `<N_high, N_low>`
//! mixture (good and bad chunks are the engine's samples with those steps from the pair's
//! noise), the cross-noise pairs (good of one noise vs bad of another), determinism for a
//! seed, resuming after the last written shard, and progress lines on a piped stderr.

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use vla_attc::dataset::{Dataset, FeatureMap};
use vla_attc::engine::{
    Caller, ContextId, Engine, EngineConfig, NoiseSpec, PlainNames, PrefillRequest, SampleRequest,
};
use vla_attc::jobs::curate::{
    self, cross_noise_seed, noise_seed, CurateOptions, Manifest, CROSS_EXPERT_BAD, CROSS_GOOD_BAD,
    EXPERT_BAD, GOOD_BAD,
};
use vla_attc::jobs::Interrupt;
use vla_attc::model::processor::Normalizers;
use vla_attc::model::{LoadOptions, Policy};

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/lerobot")
        .join(name)
}

fn options(out: &Path, seed: u64) -> CurateOptions {
    CurateOptions {
        model: fixture("tiny_pi0"),
        tokenizer: None,
        placement: Default::default(),
        dataset: fixture("tiny_dataset"),
        renames: vec![],
        out: out.to_path_buf(),
        // Frames 0, 27, 54, 81, 108 of episodes of 30, 45 and 60 frames: all but 81's
        // chunk of 50 run past their episode's end.
        frames: Some(5),
        mixture: curate::DEFAULT_MIXTURE.to_vec(),
        seed,
        shard_frames: 2,
        cross_noises: 0,
    }
}

fn load_shard(path: &Path) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(path, &Device::Cpu).unwrap()
}

fn f32s(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

fn i64s(t: &Tensor) -> Vec<i64> {
    t.to_vec1::<i64>().unwrap()
}

fn shard_bytes(dir: &Path) -> Vec<Vec<u8>> {
    let m = Manifest::load(dir).unwrap();
    m.shards
        .iter()
        .map(|s| std::fs::read(dir.join(&s.file)).unwrap())
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn curated_pairs_have_the_counts_labels_mirrors_expert_and_mixture() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("pairs");
    let summary = curate::run(&options(&out, 3), &Interrupt::default())
        .await
        .unwrap();
    assert!(summary.complete && !summary.interrupted);
    // 5 frames x 2 mixture elements x (expert-bad, good-bad) x (pair, mirrored copy).
    assert_eq!(summary.pairs, 40);
    let m = Manifest::load(&out).unwrap();
    assert_eq!(m.frames, vec![0, 27, 54, 81, 108]);
    assert_eq!(m.mixture, vec![(10, 3), (9, 2)]);
    assert_eq!(m.shards.len(), 3, "2 + 2 + 1 frames");
    assert_eq!(m.pairs, 40);
    assert_eq!(m.pairs_by_type["expert_bad"], 20);
    assert_eq!(m.pairs_by_type["good_bad"], 20);
    assert_eq!(m.pairs_by_type["mirrored"], 20);
    assert!(m.base_model_hash.starts_with("sha256:"));

    let (h, d) = (m.horizon, m.action_dim);
    let ds = Dataset::open_with(fixture("tiny_dataset"), FeatureMap::default()).unwrap();
    let norms = Normalizers::load(&fixture("tiny_pi0"), m.state_dim, d).unwrap();
    let path = fixture("tiny_pi0");
    let engine = Engine::start(EngineConfig::default(), move || {
        Policy::load(&path, &LoadOptions::default())
    })
    .await
    .unwrap();
    let cameras = ds
        .feature_map()
        .resolve_cameras(&engine.info().policy.cameras, &ds.image_features())
        .unwrap();
    let caller = Caller::default();
    let len = h * d;
    let mut seen_frames = Vec::new();
    let mut padded_frames = 0;
    for shard in &m.shards {
        let t = load_shard(&out.join(&shard.file));
        let (a, b, label) = (f32s(&t["a"]), f32s(&t["b"]), f32s(&t["label"]));
        let (frame, episode) = (i64s(&t["frame"]), i64s(&t["episode"]));
        let (kind, mirrored, mix) = (
            i64s(&t["pair_type"]),
            i64s(&t["mirrored"]),
            i64s(&t["mixture"]),
        );
        let pad = t["expert_pad"]
            .flatten_all()
            .unwrap()
            .to_vec1::<u8>()
            .unwrap();
        assert_eq!(t["a"].dims(), &[shard.pairs, h, d]);
        assert_eq!(label.len(), shard.pairs);
        let chunk = |v: &[f32], k: usize| v[k * len..(k + 1) * len].to_vec();
        for g in 0..shard.pairs / 4 {
            let k = 4 * g;
            let i = frame[k] as usize;
            seen_frames.push(i);
            assert!(frame[k..k + 4].iter().all(|&f| f as usize == i));
            assert_eq!(episode[k], ds.frame_no_images(i).unwrap().episode);
            assert_eq!(
                &kind[k..k + 4],
                &[EXPERT_BAD, EXPERT_BAD, GOOD_BAD, GOOD_BAD]
            );
            assert_eq!(&mirrored[k..k + 4], &[0, 1, 0, 1]);
            assert_eq!(&label[k..k + 4], &[1.0, 0.0, 1.0, 0.0]);
            // Mirrored copies swap a and b.
            for j in [k, k + 2] {
                assert_eq!(chunk(&a, j), chunk(&b, j + 1));
                assert_eq!(chunk(&b, j), chunk(&a, j + 1));
            }
            // The expert chunk: the dataset's actions normalized, padded at the episode end.
            let (raw, is_pad) = ds.action_chunk(i, h).unwrap();
            assert_eq!(chunk(&a, k), norms.action.normalize(&raw));
            let want_pad: Vec<u8> = is_pad.iter().map(|&p| p as u8).collect();
            assert_eq!(&pad[k * h..(k + 1) * h], &want_pad[..]);
            let past_end = i + h > ds.episode_of(i).unwrap().dataset_to_index;
            assert_eq!(want_pad.contains(&1), past_end, "frame {i}");
            padded_frames += past_end as usize;
            assert!(pad[(k + 2) * h..(k + 3) * h].iter().all(|&p| p == 0));
            // Good and bad: the engine's samples with N_high and N_low steps from the same noise.
            let mi = mix[k] as usize;
            let (hi, lo) = m.mixture[mi];
            let obs = ds.observation(i, &cameras).unwrap();
            let req = PrefillRequest::new(obs, engine.info(), &PlainNames).unwrap();
            let ctx = engine.prefill(req, &caller).await.unwrap();
            let noise = noise_seed(m.seed, i, mi);
            let draw = |steps| {
                let (engine, id, caller) = (engine.clone(), ctx.context_id.clone(), caller.clone());
                async move {
                    let req = SampleRequest::new(
                        id,
                        1,
                        steps,
                        NoiseSpec::Seed(noise),
                        engine.info(),
                        &PlainNames,
                    )
                    .unwrap();
                    engine.sample(req, &caller).await.unwrap().normalized.values
                }
            };
            assert_eq!(chunk(&a, k + 2), draw(hi).await, "good = {hi} steps");
            assert_eq!(chunk(&b, k), draw(lo).await, "bad = {lo} steps");
            assert_ne!(chunk(&a, k + 2), chunk(&b, k + 2));
            let id = ContextId::new(ctx.context_id, &PlainNames).unwrap();
            engine.release(&id, &caller).await.unwrap();
        }
        // Both mixture elements for every frame.
        let mut per_frame: HashMap<i64, Vec<i64>> = HashMap::new();
        for (f, x) in frame.iter().zip(&mix) {
            per_frame.entry(*f).or_default().push(*x);
        }
        for v in per_frame.values() {
            assert_eq!(v, &[0, 0, 0, 0, 1, 1, 1, 1]);
        }
    }
    seen_frames.dedup();
    assert_eq!(seen_frames, m.frames);
    assert_eq!(
        padded_frames,
        4 * 2,
        "4 padded frames, 2 mixture elements each"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn curation_is_deterministic_and_resumes_after_its_last_shard() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b, c) = (
        dir.path().join("a"),
        dir.path().join("b"),
        dir.path().join("c"),
    );
    curate::run(&options(&a, 11), &Interrupt::default())
        .await
        .unwrap();
    curate::run(&options(&b, 11), &Interrupt::default())
        .await
        .unwrap();
    assert_eq!(shard_bytes(&a), shard_bytes(&b), "same seed, same bytes");
    curate::run(&options(&c, 12), &Interrupt::default())
        .await
        .unwrap();
    assert_ne!(
        shard_bytes(&a),
        shard_bytes(&c),
        "another seed, other noise"
    );

    // As if b had been stopped after its first two shards.
    let mut m = Manifest::load(&b).unwrap();
    let last = m.shards.pop().unwrap();
    std::fs::remove_file(b.join(&last.file)).unwrap();
    m.pairs -= last.pairs;
    for n in m.pairs_by_type.values_mut() {
        *n -= last.pairs / 2;
    }
    m.complete = false;
    std::fs::write(b.join(curate::MANIFEST), serde_json::to_string(&m).unwrap()).unwrap();
    let resumed = curate::run(&options(&b, 11), &Interrupt::default())
        .await
        .unwrap();
    assert_eq!(resumed.frames_this_run, 1, "only the missing shard's frame");
    assert!(resumed.complete);
    assert_eq!(shard_bytes(&a), shard_bytes(&b));
    assert_eq!(Manifest::load(&a).unwrap(), Manifest::load(&b).unwrap());

    // Other settings on the same directory are refused, naming the setting.
    let e = curate::run(&options(&b, 99), &Interrupt::default())
        .await
        .unwrap_err();
    assert!(format!("{e:#}").contains("--seed"), "{e:#}");

    // Interrupted before the first frame: nothing written, and it says so.
    let stop = Interrupt::default();
    stop.trigger();
    let d = dir.path().join("d");
    let s = curate::run(&options(&d, 1), &stop).await.unwrap();
    assert!(s.interrupted && !s.complete);
    assert_eq!((s.frames_done, s.pairs), (0, 0));
    assert!(!d.join(curate::MANIFEST).exists());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cross_noise_pairs_pit_a_good_chunk_against_a_bad_one_of_another_noise() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("pairs");
    let k = 2;
    let mut o = options(&out, 5);
    o.frames = Some(2);
    o.cross_noises = k;
    let summary = curate::run(&o, &Interrupt::default()).await.unwrap();
    // Per frame and mixture element: 2 paper pairs, k + 1 cross good-bad, k expert vs a
    // cross-noise bad; each with its mirror.
    let per = 2 * (2 + (k + 1) + k);
    assert_eq!(summary.pairs, 2 * 2 * per);
    let m = Manifest::load(&out).unwrap();
    assert_eq!(m.cross_noises, k);
    assert_eq!(m.pairs_by_type["cross_good_bad"], 2 * 2 * 2 * (k + 1));
    assert_eq!(m.pairs_by_type["cross_expert_bad"], 2 * 2 * 2 * k);
    assert_eq!(m.pairs_by_type["mirrored"], summary.pairs / 2);

    let (h, d) = (m.horizon, m.action_dim);
    let len = h * d;
    let ds = Dataset::open_with(fixture("tiny_dataset"), FeatureMap::default()).unwrap();
    let path = fixture("tiny_pi0");
    let engine = Engine::start(EngineConfig::default(), move || {
        Policy::load(&path, &LoadOptions::default())
    })
    .await
    .unwrap();
    let cameras = ds
        .feature_map()
        .resolve_cameras(&engine.info().policy.cameras, &ds.image_features())
        .unwrap();
    let caller = Caller::default();
    let t = load_shard(&out.join(&m.shards[0].file));
    let (a, b, label) = (f32s(&t["a"]), f32s(&t["b"]), f32s(&t["label"]));
    let (kind, mirrored) = (i64s(&t["pair_type"]), i64s(&t["mirrored"]));
    let chunk = |v: &[f32], j: usize| v[j * len..(j + 1) * len].to_vec();
    let i = m.frames[0];
    let req = PrefillRequest::new(
        ds.observation(i, &cameras).unwrap(),
        engine.info(),
        &PlainNames,
    )
    .unwrap();
    let ctx = engine.prefill(req, &caller).await.unwrap();
    for (mi, &(hi, lo)) in m.mixture.iter().enumerate() {
        let base = mi * per;
        let mut want_kinds = vec![EXPERT_BAD, EXPERT_BAD, GOOD_BAD, GOOD_BAD];
        want_kinds.extend(std::iter::repeat_n(CROSS_GOOD_BAD, 2 * (k + 1)));
        want_kinds.extend(std::iter::repeat_n(CROSS_EXPERT_BAD, 2 * k));
        assert_eq!(&kind[base..base + per], &want_kinds[..]);
        for j in 0..per / 2 {
            let p = base + 2 * j;
            assert_eq!((label[p], label[p + 1]), (1.0, 0.0));
            assert_eq!((mirrored[p], mirrored[p + 1]), (0, 1));
            assert_eq!(chunk(&a, p), chunk(&b, p + 1));
        }
        // Noise 0 is the pair's own; noises 1..=k are the rows of the cross-noise stream.
        let draw = |n, steps, seed| {
            let (engine, id, caller) = (engine.clone(), ctx.context_id.clone(), caller.clone());
            async move {
                let req = SampleRequest::new(
                    id,
                    n,
                    steps,
                    NoiseSpec::Seed(seed),
                    engine.info(),
                    &PlainNames,
                )
                .unwrap();
                engine.sample(req, &caller).await.unwrap().normalized.values
            }
        };
        let own = noise_seed(m.seed, i, mi);
        let cross = cross_noise_seed(m.seed, i, mi);
        let mut goods = draw(1, hi, own).await;
        goods.extend(draw(k, hi, cross).await);
        let mut bads = draw(1, lo, own).await;
        bads.extend(draw(k, lo, cross).await);
        for j in 0..=k {
            let p = base + 4 + 2 * j;
            let next = (j + 1) % (k + 1);
            assert_eq!(chunk(&a, p), chunk(&goods, j), "good of noise {j}");
            assert_eq!(chunk(&b, p), chunk(&bads, next), "bad of noise {next}");
            assert_ne!(
                chunk(&b, p),
                chunk(&bads, j),
                "not the bad of its own noise"
            );
        }
        let (expert, _) = ds.action_chunk(i, h).unwrap();
        let norms = Normalizers::load(&fixture("tiny_pi0"), m.state_dim, d).unwrap();
        for j in 1..=k {
            let p = base + 4 + 2 * (k + 1) + 2 * (j - 1);
            assert_eq!(chunk(&a, p), norms.action.normalize(&expert));
            assert_eq!(
                chunk(&b, p),
                chunk(&bads, j),
                "expert vs the bad of noise {j}"
            );
        }
    }
    let id = ContextId::new(ctx.context_id, &PlainNames).unwrap();
    engine.release(&id, &caller).await.unwrap();

    // Another --cross-noises on the same directory is refused, naming it.
    o.cross_noises = 1;
    let e = curate::run(&o, &Interrupt::default()).await.unwrap_err();
    assert!(format!("{e:#}").contains("--cross-noises"), "{e:#}");
}

/// With stderr not a terminal, `curate` logs progress lines (the bar is hidden there).
#[test]
fn curate_logs_progress_lines_when_stderr_is_piped() {
    let dir = tempfile::tempdir().unwrap();
    common::progress_lines(
        std::process::Command::new(env!("CARGO_BIN_EXE_vla-attc"))
            .args(["curate", "--model"])
            .arg(fixture("tiny_pi0"))
            .arg("--dataset")
            .arg(fixture("tiny_dataset"))
            .arg("--out")
            .arg(dir.path().join("pairs"))
            .args(["--frames", "3", "--cross-noises", "1"]),
        "curate",
        3,
    );
}
