//! Model benchmarks on the `bench` preset (SPEC section 7/10): vision, prefill, and sample
//! for N = 1, 2, 4, 8, 16, 32 on one shared prefix, plus a plain 1024^3 matmul in the same
//! run as the machine's yardstick.
//!
//! `cargo bench --bench model`; the checkpoint is written by `make-tiny --preset bench` into
//! a temp dir at start.

use candle_core::{Device, Tensor};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use vla_attc::model::make_tiny::{write_checkpoint, MakeTinyOptions, Preset};
use vla_attc::model::{LoadOptions, Pixels, Policy, PolicyKind, RawImage, RawObservation};

fn observation() -> RawObservation {
    let img = |seed: u8| Pixels::Rgb8 {
        height: 224,
        width: 224,
        data: (0..224 * 224 * 3)
            .map(|i| ((i * 7) as u8).wrapping_add(seed))
            .collect(),
    };
    RawObservation {
        images: vec![
            RawImage {
                camera: "base_0_rgb".into(),
                pixels: img(0),
            },
            RawImage {
                camera: "left_wrist_0_rgb".into(),
                pixels: img(99),
            },
        ],
        state: vec![0.1; 8],
        instruction: String::new(),
        // 48 text tokens, as the preset's yardstick prompt.
        token_ids: (0..48).map(|i| 4 + i % 200).collect(),
    }
}

fn benches(c: &mut Criterion) {
    let dir = tempfile::tempdir().unwrap();
    write_checkpoint(&MakeTinyOptions {
        kind: PolicyKind::Pi0,
        preset: Preset::Bench,
        seed: 0,
        out: dir.path().to_path_buf(),
    })
    .unwrap();
    let policy = Policy::load(dir.path(), &LoadOptions::default()).unwrap();
    let obs = policy.preprocess(&observation()).unwrap();

    let mut g = c.benchmark_group("yardstick");
    g.sample_size(20);
    let a = Tensor::randn(0f32, 1.0, (1024, 1024), &Device::Cpu).unwrap();
    let b = Tensor::randn(0f32, 1.0, (1024, 1024), &Device::Cpu).unwrap();
    g.throughput(Throughput::Elements(2 * 1024 * 1024 * 1024));
    g.bench_function("matmul_1024", |bch| bch.iter(|| a.matmul(&b).unwrap()));
    g.finish();

    let mut g = c.benchmark_group("model");
    g.sample_size(10);
    // 10.45 GFLOP for SigLIP + projector, 60.55 GFLOP for the whole prefix (SPEC section 10).
    g.throughput(Throughput::Elements(10_450_000_000));
    g.bench_function("vision", |bch| {
        bch.iter(|| policy.embed_prefix(&obs).unwrap())
    });
    g.throughput(Throughput::Elements(60_550_000_000));
    g.bench_function("prefill", |bch| bch.iter(|| policy.prefill(&obs).unwrap()));
    g.finish();

    let ctx = policy.prefill(&obs).unwrap();
    let mut g = c.benchmark_group("sample");
    g.sample_size(10);
    for n in [1usize, 2, 4, 8, 16, 32] {
        let noise = vla_attc_noise(n);
        g.throughput(Throughput::Elements(n as u64));
        g.bench_with_input(BenchmarkId::from_parameter(n), &n, |bch, &n| {
            bch.iter(|| policy.sample(&ctx, &noise, n, 10).unwrap())
        });
    }
    g.finish();
}

fn vla_attc_noise(n: usize) -> Vec<f32> {
    Tensor::randn(0f32, 1.0, n * 50 * 32, &Device::Cpu)
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
}

criterion_group!(model, benches);
criterion_main!(model);
