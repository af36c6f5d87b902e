//! VLA-ATTC benchmarks on the `bench` preset: DTW (H = 50; D = 7, 14, 32), the critic
//! (per-context features, and a full N = 16 tournament), and Act in NEVER / AUTO (80th
//! percentile of a calibration made on the same stream of observations) / ALWAYS through
//! the in-process engine.
//!
//! `cargo bench --bench attc`.

use std::time::Duration;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use vla_attc::engine::{
    ActRequest, Caller, ClutchMode, ClutchOptions, ContextId, CriticSource, Engine, EngineConfig,
    NoiseSpec, PlainNames, PrefillRequest, SampleRequest, Selector,
};
use vla_attc::method::calibration::Calibration;
use vla_attc::method::dtw::{dtw, DtwScratch};
use vla_attc::method::noise::seeded_noise;
use vla_attc::method::tournament::run_tournament;
use vla_attc::model::critic::Critic;
use vla_attc::model::make_tiny::{write_checkpoint, MakeTinyOptions, Preset};
use vla_attc::model::{LoadOptions, Pixels, Policy, PolicyKind, RawImage, RawObservation};

/// A stream of distinct observations (image content and state vary with `i`).
fn observation(i: usize) -> RawObservation {
    let img = |seed: usize| Pixels::Rgb8 {
        height: 224,
        width: 224,
        data: (0..224 * 224 * 3)
            .map(|p| ((p * 7 + seed * 131 + (p / 672) * i) % 256) as u8)
            .collect(),
    };
    RawObservation {
        images: vec![
            RawImage {
                camera: "base_0_rgb".into(),
                pixels: img(i),
            },
            RawImage {
                camera: "left_wrist_0_rgb".into(),
                pixels: img(i + 1000),
            },
        ],
        state: (0..8).map(|k| ((i * 8 + k) as f32 * 0.37).sin()).collect(),
        instruction: String::new(),
        token_ids: (0..48).map(|t| 4 + ((t + i) % 200) as u32).collect(),
    }
}

/// An Act at p80 with 16 candidates and the critic.
fn act_request(engine: &Engine, obs: RawObservation, mode: ClutchMode, seed: u64) -> ActRequest {
    let clutch = ClutchOptions {
        percentile: Some(80.0),
        num_candidates: 16,
        selector: Selector::Critic,
        ..ClutchOptions::mode(mode)
    };
    ActRequest::new(
        obs,
        clutch,
        NoiseSpec::Seed(seed),
        false,
        engine,
        &PlainNames,
    )
    .unwrap()
}

fn dtw_benches(c: &mut Criterion) {
    let mut g = c.benchmark_group("dtw");
    for d in [7usize, 14, 32] {
        let a = seeded_noise(1, 1, 50, d);
        let b = seeded_noise(2, 1, 50, d);
        let mut scratch = DtwScratch::with_capacity(50, d);
        g.bench_with_input(BenchmarkId::new("h50", d), &d, |bch, &d| {
            bch.iter(|| dtw(&a, &b, d, &mut scratch))
        });
    }
    g.finish();
}

fn model_benches(c: &mut Criterion) {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("model");
    write_checkpoint(&MakeTinyOptions {
        kind: PolicyKind::Pi0,
        preset: Preset::Bench,
        seed: 0,
        out: model.clone(),
    })
    .unwrap();
    let policy = Policy::load(&model, &LoadOptions::default()).unwrap();
    let critic_dir = dir.path().join("critic");
    // docs/MODEL.md#bench-preset: critic d_model 256, depth 6 (= VLM depth), N_q 8.
    Critic::write_random(&policy, 256, 0, &critic_dir).unwrap();
    let critic = Critic::load(&critic_dir, &policy).unwrap();

    // The critic on one context: feature projection once, then a 16-candidate tournament.
    let obs = policy.preprocess(&observation(0)).unwrap();
    let ctx = policy.prefill_with(&obs, true).unwrap();
    let n = 16;
    let padded = policy
        .sample(&ctx, &seeded_noise(3, n, 50, 32), n, 10)
        .unwrap();
    let cands = policy.slice_actions(&padded, n);
    let len = 50 * policy.info().action_dim;
    let mut g = c.benchmark_group("critic");
    g.sample_size(20);
    g.bench_function("context", |bch| {
        bch.iter(|| critic.context(&policy, &ctx).unwrap())
    });
    let cctx = critic.context(&policy, &ctx).unwrap();
    g.bench_function("tournament_16", |bch| {
        bch.iter(|| {
            run_tournament(n, |pairs| {
                let mut a = Vec::with_capacity(pairs.len() * len);
                let mut b = Vec::with_capacity(pairs.len() * len);
                for &(i, j) in pairs {
                    a.extend_from_slice(&cands[i * len..(i + 1) * len]);
                    b.extend_from_slice(&cands[j * len..(j + 1) * len]);
                }
                critic.compare(&cctx, &a, &b, pairs.len(), false)
            })
            .unwrap()
        })
    });
    g.finish();
    drop(policy);

    // Act through the engine (worker thread, queue, clutch), with the critic loaded.
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let start = |calibration: Option<Calibration>| {
        let model = model.clone();
        rt.block_on(Engine::start(
            EngineConfig {
                calibration,
                critic: Some(CriticSource::Dir(critic_dir.clone())),
                ..EngineConfig::default()
            },
            move || Policy::load(&model, &LoadOptions::default()),
        ))
        .unwrap()
    };
    let engine = start(None);
    // Calibrate on the same stream: U of two draws per observation.
    let stream = 20;
    let mut us = Vec::with_capacity(stream);
    for i in 0..stream {
        let req = PrefillRequest::new(observation(i), engine.info(), &PlainNames).unwrap();
        let p = rt
            .block_on(engine.prefill(req, &Caller::default()))
            .unwrap();
        let noise = NoiseSpec::Seed(i as u64);
        let req = SampleRequest::new(
            p.context_id.clone(),
            2,
            0,
            noise,
            engine.info(),
            &PlainNames,
        )
        .unwrap();
        let s = rt.block_on(engine.sample(req, &Caller::default())).unwrap();
        us.push(s.uncertainty);
        let id = ContextId::new(p.context_id, &PlainNames).unwrap();
        rt.block_on(engine.release(&id, &Caller::default()))
            .unwrap();
    }
    let calibration = Calibration::from_samples(&us, 10, "bench").unwrap();
    drop(engine);
    let engine = start(Some(calibration));

    let mut g = c.benchmark_group("act");
    g.sample_size(10);
    g.measurement_time(Duration::from_secs(20));
    for (name, mode) in [
        ("never", ClutchMode::Never),
        ("auto_p80", ClutchMode::Auto),
        ("always_16", ClutchMode::Always),
    ] {
        let mut i = 0usize;
        g.bench_function(name, |bch| {
            bch.iter(|| {
                i += 1;
                let req = act_request(&engine, observation(i % stream), mode, i as u64);
                rt.block_on(engine.act(req, &Caller::default())).unwrap()
            })
        });
    }
    g.finish();

    // The split of one step (the engine's own Timing), and AUTO's deliberation rate on
    // the stream, printed for the notes.
    for (name, mode) in [
        ("never", ClutchMode::Never),
        ("auto_p80", ClutchMode::Auto),
        ("always_16", ClutchMode::Always),
    ] {
        let (mut pre, mut smp, mut crit, mut tot, mut trig) = (0u64, 0u64, 0u64, 0u64, 0usize);
        for i in 0..stream {
            let req = act_request(&engine, observation(i), mode, 1000 + i as u64);
            let out = rt.block_on(engine.act(req, &Caller::default())).unwrap();
            pre += out.timing.prefill_us;
            smp += out.timing.sample_us;
            crit += out.timing.critic_us;
            tot += out.timing.total_us;
            trig += out.deliberation.triggered as usize;
        }
        let k = stream as u64 * 1000;
        eprintln!(
            "split {name}: mean total {} ms = prefill {} ms + sample {} ms + critic {} ms; deliberated {trig}/{stream}",
            tot / k,
            pre / k,
            smp / k,
            crit / k
        );
    }
}

criterion_group!(attc, dtw_benches, model_benches);
criterion_main!(attc);
