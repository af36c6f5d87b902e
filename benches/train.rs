//! Critic training throughput (pairs per second of optimizer steps: forward through the
//! critic and the query tokens' pass through the frozen VLM, focal loss, backward, AdamW)
//! on the `tiny` and `bench` presets, with pairs curated from the fixture dataset.
//!
//! `cargo bench --bench train` (criterion reports time per run of `STEPS` steps and the
//! throughput in pairs/s; loading, prefills and evaluation are not measured).

use std::path::{Path, PathBuf};
use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use vla_attc::jobs::curate::{self, CurateOptions};
use vla_attc::jobs::train::{self, TrainOptions};
use vla_attc::jobs::Interrupt;
use vla_attc::model::make_tiny::{write_checkpoint, MakeTinyOptions, Preset};
use vla_attc::model::PolicyKind;

const BATCH: usize = 32;

fn setup(preset: Preset, dir: &Path) -> (PathBuf, PathBuf) {
    let model = dir.join("model");
    write_checkpoint(&MakeTinyOptions {
        kind: PolicyKind::Pi0,
        preset,
        seed: 0,
        out: model.clone(),
    })
    .unwrap();
    let pairs = dir.join("pairs");
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(curate::run(
        &CurateOptions {
            model: model.clone(),
            tokenizer: None,
            placement: Default::default(),
            dataset: PathBuf::from(env!("CARGO_MANIFEST_DIR"))
                .join("tests/fixtures/lerobot/tiny_dataset"),
            renames: vec![],
            out: pairs.clone(),
            frames: Some(8),
            mixture: curate::DEFAULT_MIXTURE.to_vec(),
            seed: 0,
            shard_frames: 8,
            cross_noises: curate::DEFAULT_CROSS_NOISES,
        },
        &Interrupt::default(),
    ))
    .unwrap();
    (model, pairs)
}

fn bench_train(c: &mut Criterion) {
    let mut g = c.benchmark_group("train_critic");
    g.sample_size(10);
    g.measurement_time(Duration::from_secs(20));
    for (name, preset, d_model, steps) in [
        ("tiny", Preset::Tiny, 64, 20),
        ("bench", Preset::Bench, 256, 4),
    ] {
        let dir = tempfile::tempdir().unwrap();
        let (model, pairs) = setup(preset, dir.path());
        g.throughput(Throughput::Elements((BATCH * steps) as u64));
        g.bench_function(format!("{name}/{steps}_steps_batch_{BATCH}"), |b| {
            b.iter_custom(|iters| {
                let mut total = Duration::ZERO;
                for k in 0..iters {
                    let out = dir.path().join(format!("run{k}"));
                    let o = TrainOptions {
                        d_model,
                        steps,
                        batch_size: BATCH,
                        warmup: 1,
                        checkpoint_every: 0,
                        eval_every: 0,
                        holdout: 0.0,
                        ..TrainOptions::new(model.clone(), pairs.clone(), out.clone())
                    };
                    let s = train::run(&o, &Interrupt::default()).unwrap();
                    total += Duration::from_secs_f64(s.train_seconds);
                    let _ = std::fs::remove_dir_all(&out);
                }
                total
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench_train);
criterion_main!(benches);
