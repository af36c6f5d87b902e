//! Model benchmarks on the `bench` preset (`docs/MODEL.md#bench-preset`, `#performance-arithmetic`): preprocessing
//! (two 640x480 or 32x32 cameras to 224x224), vision, prefill, and sample
//! for N = 1, 2, 4, 8, 16, 32 on one shared prefix, plus a plain 1024^3 matmul in the same
//! run as the machine's yardstick (candle's, and through the model's linear layer, which is
//! OpenBLAS with `--features openblas`); for the iteration-level scheduler, `prefill_batch` of
//! B = 1, 2, 4, 8 observations and one Euler step over R rows from R different contexts
//! against R rows on one context (R = 1, 16, 64); and the cost of RTC guidance on a
//! NEVER-like sample of one chunk.
//!
//! `cargo bench --bench model` (`-- 'prefill_batch|step'` for the scheduler's parts); the
//! checkpoint is written by `make-tiny --preset bench` into a temp dir at start. Contexts the
//! filtered-out benchmarks would need are prefilled only when a benchmark that needs them
//! runs. With `VLA_ATTC_BENCH_CPU_TIME=1` every benchmark measures the process's CPU time
//! (all threads) instead of wall time: on a machine shared with other work, wall time counts
//! the time other processes hold the cores, CPU time counts only ours.

use candle_core::{Device, Tensor};
use std::time::Duration;

use criterion::measurement::{Measurement, ValueFormatter};
use criterion::{BenchmarkId, Criterion, Throughput};
use std::sync::OnceLock;
use vla_attc::model::layers::Linear;
use vla_attc::model::make_tiny::{write_checkpoint, MakeTinyOptions, Preset};

use vla_attc::model::{
    LoadOptions, Pixels, Policy, PolicyKind, PrefixContext, PreparedObservation, RawImage,
    RawObservation, RtcConfig, RtcSchedule, StepGroup,
};

fn observation() -> RawObservation {
    observation_k(0)
}

/// Observation `k`: images and state varied by `k` (every context differs).
fn observation_k(k: usize) -> RawObservation {
    let img = |seed: u8| Pixels::Rgb8 {
        height: 224,
        width: 224,
        data: (0..224 * 224 * 3)
            .map(|i| ((i * 7) as u8).wrapping_add(seed).wrapping_add(k as u8))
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
        state: vec![0.1 + 0.01 * k as f32; 8],
        instruction: String::new(),
        // 48 text tokens, as the preset's yardstick prompt.
        token_ids: (0..48).map(|i| 4 + i % 200).collect(),
    }
}

fn benches<M: Measurement + 'static>(c: &mut Criterion<M>) {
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
    // The same product through the model's linear layer: candle's matmul, or OpenBLAS in a
    // `--features openblas` build (src/model/blas.rs).
    let linear = Linear::new(&b.t().unwrap(), None).unwrap();
    g.bench_function("linear_1024", |bch| {
        bch.iter(|| linear.forward(&a).unwrap())
    });
    g.finish();

    // Preprocessing as the front end's threads run it (decode lanes): two cameras resized
    // to 224 x 224 with padding, the state normalized, the prompt tokenized.
    let mut g = c.benchmark_group("preprocess");
    for (h, w) in [(480usize, 640usize), (32, 32)] {
        let mut raw = observation();
        for (k, im) in raw.images.iter_mut().enumerate() {
            im.pixels = Pixels::Rgb8 {
                height: h as u32,
                width: w as u32,
                data: (0..h * w * 3).map(|i| (i * 7 + k * 31) as u8).collect(),
            };
        }
        g.bench_function(format!("{w}x{h}"), |bch| {
            bch.iter(|| policy.preprocess(&raw).unwrap())
        });
    }
    g.finish();

    let mut g = c.benchmark_group("model");
    g.sample_size(10);
    // 10.45 GFLOP for SigLIP + projector, 60.55 GFLOP for the whole prefix (`docs/MODEL.md#performance-arithmetic`).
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

    // The scheduler's batched prefill: B different observations in one pass.
    let prepared: Vec<PreparedObservation> = (0..64)
        .map(|k| policy.preprocess(&observation_k(k)).unwrap())
        .collect();
    let mut g = c.benchmark_group("prefill_batch");
    g.sample_size(10);
    for b in [1usize, 2, 4, 8] {
        let refs: Vec<&PreparedObservation> = prepared[..b].iter().collect();
        g.throughput(Throughput::Elements(b as u64));
        g.bench_with_input(BenchmarkId::from_parameter(b), &b, |bch, _| {
            bch.iter(|| policy.prefill_batch(&refs, false).unwrap())
        });
    }
    g.finish();

    // One Euler step over R rows: R groups of one row on R different contexts, against one
    // group of R rows on one context (both at step 0 of 10).
    let contexts: OnceLock<Vec<PrefixContext>> = OnceLock::new();
    let contexts = || {
        contexts.get_or_init(|| {
            prepared
                .chunks(8)
                .flat_map(|c| {
                    let refs: Vec<&PreparedObservation> = c.iter().collect();
                    policy.prefill_batch(&refs, false).unwrap()
                })
                .collect()
        })
    };
    let per = 50 * 32;
    let mut g = c.benchmark_group("step");
    g.sample_size(10);
    for r in [1usize, 16, 64] {
        let noise = vla_attc_noise(r);
        g.throughput(Throughput::Elements(r as u64));
        g.bench_with_input(BenchmarkId::new("one_context", r), &r, |bch, &r| {
            bch.iter(|| {
                let mut groups = [policy.step_group(&ctx, &noise, r, 10, None).unwrap()];
                policy.euler_step(&mut groups).unwrap();
                groups
            })
        });
        // R groups of one row on the same context: the per-group overhead without the
        // memory traffic of R different prefixes.
        g.bench_with_input(BenchmarkId::new("groups_one_context", r), &r, |bch, &r| {
            bch.iter(|| {
                let mut groups: Vec<StepGroup<'_>> = (0..r)
                    .map(|i| {
                        let rows = &noise[i * per..(i + 1) * per];
                        policy.step_group(&ctx, rows, 1, 10, None).unwrap()
                    })
                    .collect();
                policy.euler_step(&mut groups).unwrap();
                groups
            })
        });
        g.bench_with_input(BenchmarkId::new("contexts", r), &r, |bch, &r| {
            let ctxs = contexts();
            bch.iter(|| {
                let mut groups: Vec<StepGroup<'_>> = (0..r)
                    .map(|i| {
                        let rows = &noise[i * per..(i + 1) * per];
                        policy.step_group(&ctxs[i], rows, 1, 10, None).unwrap()
                    })
                    .collect();
                policy.euler_step(&mut groups).unwrap();
                groups
            })
        });
    }
    g.finish();

    // RTC guidance cost: a NEVER-like sample (one chunk, 10 steps) with and without it.
    let left = vla_attc_noise(1)[..25 * 7].to_vec();
    let guidance = policy
        .guidance(
            &left,
            25,
            &RtcConfig {
                schedule: RtcSchedule::Linear,
                inference_delay: 3,
                execution_horizon: 10,
                max_guidance_weight: 10.0,
            },
        )
        .unwrap();
    let noise = vla_attc_noise(1);
    let mut g = c.benchmark_group("rtc");
    g.sample_size(10);
    g.bench_function("sample_plain", |bch| {
        bch.iter(|| policy.sample(&ctx, &noise, 1, 10).unwrap())
    });
    g.bench_function("sample_guided", |bch| {
        bch.iter(|| {
            policy
                .sample_guided(&ctx, &noise, 1, 10, Some(&guidance))
                .unwrap()
        })
    });
    g.finish();
}

fn vla_attc_noise(n: usize) -> Vec<f32> {
    Tensor::randn(0f32, 1.0, n * 50 * 32, &Device::Cpu)
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
}

/// The CPU time of this process, all threads (`CLOCK_PROCESS_CPUTIME_ID`).
fn process_cpu_time() -> Duration {
    #[repr(C)]
    struct Timespec {
        tv_sec: i64,
        tv_nsec: i64,
    }
    extern "C" {
        fn clock_gettime(clock: i32, tp: *mut Timespec) -> i32;
    }
    const CLOCK_PROCESS_CPUTIME_ID: i32 = 2;
    let mut ts = Timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: a valid pointer to a timespec of the platform's layout (Linux x86-64/aarch64).
    let rc = unsafe { clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
    assert_eq!(rc, 0, "clock_gettime(CLOCK_PROCESS_CPUTIME_ID)");
    Duration::new(ts.tv_sec as u64, ts.tv_nsec as u32)
}

/// Criterion measurement: CPU time of the process instead of wall time.
struct CpuTime;

impl Measurement for CpuTime {
    type Intermediate = Duration;
    type Value = Duration;
    fn start(&self) -> Duration {
        process_cpu_time()
    }
    fn end(&self, start: Duration) -> Duration {
        process_cpu_time().saturating_sub(start)
    }
    fn add(&self, a: &Duration, b: &Duration) -> Duration {
        *a + *b
    }
    fn zero(&self) -> Duration {
        Duration::ZERO
    }
    fn to_f64(&self, v: &Duration) -> f64 {
        v.as_nanos() as f64
    }
    fn formatter(&self) -> &dyn ValueFormatter {
        &CpuFormatter
    }
}

/// Values are CPU nanoseconds; shown as CPU milliseconds.
struct CpuFormatter;

impl ValueFormatter for CpuFormatter {
    fn scale_values(&self, _typical: f64, values: &mut [f64]) -> &'static str {
        for v in values.iter_mut() {
            *v /= 1e6;
        }
        "ms(cpu)"
    }
    fn scale_throughputs(&self, _typical: f64, t: &Throughput, values: &mut [f64]) -> &'static str {
        let n = match *t {
            Throughput::Elements(n)
            | Throughput::Bytes(n)
            | Throughput::BytesDecimal(n)
            | Throughput::Bits(n) => n,
        } as f64;
        for v in values.iter_mut() {
            *v = n * 1e9 / *v;
        }
        "elem/s(cpu)"
    }
    fn scale_for_machines(&self, _values: &mut [f64]) -> &'static str {
        "ns(cpu)"
    }
}

fn main() {
    // The threads every subcommand runs with (`cli::threads`), before any thread starts.
    vla_attc::cli::threads::configure(None);
    if std::env::var_os("VLA_ATTC_BENCH_CPU_TIME").is_some() {
        let mut c = Criterion::default()
            .with_measurement(CpuTime)
            .configure_from_args();
        benches(&mut c);
        c.final_summary();
    } else {
        let mut c = Criterion::default().configure_from_args();
        benches(&mut c);
        c.final_summary();
    }
}
