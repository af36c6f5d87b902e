//! Any checkpoint's request path, for side-by-side runs with LeRobot on the same directory
//! (`benches/peer/run.sh`): `checkpoint/prefill` (vision tower + VLM over the prefix),
//! `checkpoint/never` (prefill + one chunk: the NEVER step) and `checkpoint/sample_16`
//! (16 chunks on one prefix in one batch: the clutch's deliberation; and, in the JSON
//! mode below, `vision`: the prefix embedding alone), with the 1024^3
//! matmul as the machine's yardstick in the same run.
//!
//! `VLA_ATTC_BENCH_MODEL=DIR cargo bench --bench checkpoint` (default: the tiny SmolVLA
//! fixture). The observation has every declared camera at its declared size (config.json),
//! a zero state and a 48-token prompt; the steps are the checkpoint's default. With
//! `VLA_ATTC_BENCH_RUNS=N` each case runs N times after one warm-up instead of criterion's
//! (at least 10) samples, and one JSON line of milliseconds per run is printed in the peer
//! script's format: for checkpoints where one run takes seconds (`--preset full`).

use std::path::PathBuf;

use candle_core::{Device, Tensor};
use criterion::{Criterion, Throughput};
use vla_attc::model::config::LeRobotConfig;
use vla_attc::model::{LoadOptions, Pixels, Policy, RawImage, RawObservation};

fn main() {
    // The threads and the allocator as `serve` sets them (src/cli/threads.rs, alloc.rs):
    // without the thread count published, candle reads /proc/cpuinfo at every matmul.
    vla_attc::cli::threads::configure(None);
    vla_attc::cli::alloc::one_arena();
    let dir = std::env::var_os("VLA_ATTC_BENCH_MODEL")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/lerobot/tiny_smolvla")
        });
    let cfg = LeRobotConfig::load(&dir).unwrap();
    let t0 = std::time::Instant::now();
    let policy = Policy::load(&dir, &LoadOptions::default()).unwrap();
    eprintln!(
        "checkpoint {} ({}) loaded in {:.1} s",
        dir.display(),
        policy.info().kind.as_str(),
        t0.elapsed().as_secs_f64()
    );
    vla_attc::cli::alloc::keep_freed_memory();
    let info = policy.info().clone();
    let images = cfg
        .input_features
        .iter()
        .filter(|(_, f)| f.kind == "VISUAL")
        .map(|(k, f)| {
            let (h, w) = (f.shape[1], f.shape[2]);
            RawImage {
                camera: k.trim_start_matches("observation.images.").to_string(),
                pixels: Pixels::Rgb8 {
                    height: h as u32,
                    width: w as u32,
                    data: (0..h * w * 3).map(|i| (i * 7 % 251) as u8).collect(),
                },
            }
        })
        .collect();
    let raw = RawObservation {
        images,
        state: vec![0.0; info.state_dim],
        instruction: String::new(),
        token_ids: (0..48).map(|i| 4 + i % 200).collect(),
    };
    let obs = policy.preprocess(&raw).unwrap();
    let steps = info.default_steps;
    let noise = |n: usize| -> Vec<f32> {
        (0..n * info.horizon * info.max_action_dim)
            .map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0)
            .collect()
    };
    let (n1, n16) = (noise(1), noise(16));
    let never = || {
        let ctx = policy.prefill(&obs).unwrap();
        policy.sample(&ctx, &n1, 1, steps).unwrap()
    };
    let a = Tensor::randn(0f32, 1.0, (1024, 1024), &Device::Cpu).unwrap();
    let b = Tensor::randn(0f32, 1.0, (1024, 1024), &Device::Cpu).unwrap();

    if let Some(runs) = std::env::var("VLA_ATTC_BENCH_RUNS")
        .ok()
        .and_then(|v| v.parse::<usize>().ok())
    {
        let timed = |f: &dyn Fn()| -> Vec<f64> {
            f();
            (0..runs)
                .map(|_| {
                    let t = std::time::Instant::now();
                    f();
                    t.elapsed().as_secs_f64() * 1e3
                })
                .collect()
        };
        // `VLA_ATTC_BENCH_ONLY=vision,prefill` runs only those cases.
        let only = std::env::var("VLA_ATTC_BENCH_ONLY").unwrap_or_default();
        let want = |k: &str| only.is_empty() || only.split(',').any(|o| o == k);
        let mut out = serde_json::json!({"model": dir.display().to_string()});
        let ctx = want("sample_16").then(|| policy.prefill(&obs).unwrap());
        let cases: [(&str, &dyn Fn()); 5] = [
            ("matmul_1024", &|| {
                a.matmul(&b).unwrap();
            }),
            ("vision", &|| {
                policy.embed_prefix(&obs).unwrap();
            }),
            ("prefill", &|| {
                policy.prefill(&obs).unwrap();
            }),
            ("never", &|| {
                never();
            }),
            ("sample_16", &|| {
                let ctx = ctx.as_ref().expect("prefilled for sample_16");
                policy.sample(ctx, &n16, 16, steps).unwrap();
            }),
        ];
        for (name, f) in cases {
            if want(name) {
                out[format!("{name}_ms")] = serde_json::json!(timed(f));
            }
        }
        println!("{out}");
        return;
    }

    let mut c = Criterion::default().configure_from_args();
    let mut g = c.benchmark_group("checkpoint");
    g.sample_size(10);
    g.throughput(Throughput::Elements(2 * 1024 * 1024 * 1024));
    g.bench_function("matmul_1024", |bch| bch.iter(|| a.matmul(&b).unwrap()));
    g.throughput(Throughput::Elements(1));
    g.bench_function("prefill", |bch| bch.iter(|| policy.prefill(&obs).unwrap()));
    g.bench_function("never", |bch| bch.iter(never));
    let ctx = policy.prefill(&obs).unwrap();
    g.bench_function("sample_16", |bch| {
        bch.iter(|| policy.sample(&ctx, &n16, 16, steps).unwrap())
    });
    g.finish();
    c.final_summary();
}
