//! The iteration-level scheduler, through the engine: requests batched together answer what
//! they answer alone (LeRobot goldens included, requests joining mid-flight), a caller gone
//! mid-batch takes its rows out, a full queue refuses at once under a mixed load, no request
//! waits past the starvation bound beside a stream of ALWAYS steps (nor do they), and the
//! load-aware clutch sheds an AUTO deliberation that cannot finish inside its deadline
//! (ALWAYS never sheds), and a step that cannot finish in time does not start.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use vla_attc::engine::{
    ActOutput, ActRequest, Caller, ClutchMode, ClutchOptions, Engine, EngineConfig, EngineError,
    IterationHook, NoiseSpec, PlainNames, SchedulerConfig, Shed,
};
use vla_attc::model::{LoadOptions, Policy, RawObservation};
use vla_attc::telemetry::Metrics;

mod common;
use common::{fixture_dir, max_abs_diff, Golden};

async fn engine(kind: &str, config: EngineConfig) -> Engine {
    let dir = fixture_dir(kind);
    Engine::start(config, move || Policy::load(&dir, &LoadOptions::default()))
        .await
        .expect("engine")
}

/// An engine with the defaults and its metrics, to read what it ran.
async fn engine_with_metrics(kind: &str) -> (Engine, Arc<Metrics>) {
    let metrics = Metrics::new("");
    let config = EngineConfig {
        metrics: Arc::clone(&metrics),
        ..EngineConfig::default()
    };
    (engine(kind, config).await, metrics)
}

fn act_request(
    e: &Engine,
    obs: RawObservation,
    clutch: ClutchOptions,
    noise: NoiseSpec,
) -> ActRequest {
    ActRequest::new(obs, clutch, noise, false, e, &PlainNames).expect("valid")
}

async fn act(e: &Engine, req: ActRequest, caller: &Caller) -> Result<ActOutput, EngineError> {
    e.act(req, caller).await
}

/// Golden row `b`'s observation and noise as a NEVER Act.
fn golden_never(e: &Engine, g: &Golden, b: usize) -> ActRequest {
    let p = &e.info().policy;
    let noise = g.row_f32("in.noise", b);
    act_request(
        e,
        g.observation(b),
        ClutchOptions::mode(ClutchMode::Never),
        NoiseSpec::explicit(1, p.horizon, p.max_action_dim, noise),
    )
}

/// The LeRobot goldens, each Act alone and then all at once beside AUTO / ALWAYS steps of
/// other observations that join while they sample: the same chunks within 1e-5, and
/// LeRobot's within 1e-4.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn batched_requests_answer_what_they_answer_alone() {
    for kind in ["tiny_pi0", "tiny_pi05"] {
        let e = engine(kind, EngineConfig::default()).await;
        let g = Golden::load(kind);
        let rows = g.get("in.noise").dims()[0];
        let mut alone = Vec::new();
        for b in 0..rows {
            alone.push(
                act(&e, golden_never(&e, &g, b), &Caller::default())
                    .await
                    .unwrap(),
            );
        }
        // Everything at once: the goldens, and AUTO (threshold 0: it deliberates) and
        // ALWAYS steps of the same observations with seeds, admitted while the others run.
        let mut tasks = Vec::new();
        for b in 0..rows {
            let (e2, req) = (e.clone(), golden_never(&e, &g, b));
            tasks.push(tokio::spawn(async move {
                act(&e2, req, &Caller::default()).await
            }));
            for (mode, seed) in [
                (ClutchMode::Auto, 10 + b as u64),
                (ClutchMode::Always, 20 + b as u64),
            ] {
                let clutch = ClutchOptions {
                    threshold: Some(0.0),
                    num_candidates: 5,
                    ..ClutchOptions::mode(mode)
                };
                let req = act_request(&e, g.observation(b), clutch, NoiseSpec::Seed(seed));
                let e2 = e.clone();
                tasks.push(tokio::spawn(async move {
                    tokio::time::sleep(Duration::from_millis(5 * seed)).await;
                    act(&e2, req, &Caller::default()).await
                }));
            }
        }
        let mut together = Vec::new();
        for t in tasks {
            together.push(t.await.unwrap().unwrap());
        }
        for b in 0..rows {
            let batched = &together[3 * b];
            let d = max_abs_diff(&alone[b].chunk.values, &batched.chunk.values);
            assert!(
                d <= 1e-5,
                "{kind} row {b}: batched differs from alone by {d}"
            );
            let want = g.row_f32("out.actions", b);
            let d = max_abs_diff(&want, &batched.chunk.values);
            assert!(d <= 1e-4, "{kind} row {b}: {d} from LeRobot");
            // The deliberating steps: the same as alone, too.
            for k in 1..3 {
                let other = &together[3 * b + k];
                let again = {
                    let (mode, seed) = if k == 1 {
                        (ClutchMode::Auto, 10 + b as u64)
                    } else {
                        (ClutchMode::Always, 20 + b as u64)
                    };
                    let clutch = ClutchOptions {
                        threshold: Some(0.0),
                        num_candidates: 5,
                        ..ClutchOptions::mode(mode)
                    };
                    let req = act_request(&e, g.observation(b), clutch, NoiseSpec::Seed(seed));
                    act(&e, req, &Caller::default()).await.unwrap()
                };
                assert!(other.deliberation.triggered && again.deliberation.triggered);
                assert_eq!(
                    other.deliberation.winner, again.deliberation.winner,
                    "{kind} {b} {k}"
                );
                assert!(
                    (other.deliberation.uncertainty - again.deliberation.uncertainty).abs() <= 1e-4
                );
                let d = max_abs_diff(&other.chunk.values, &again.chunk.values);
                assert!(d <= 1e-5, "{kind} row {b} step {k}: {d}");
            }
        }
    }
}

fn wide(e: &Engine, candidates: usize, steps: usize, seed: u64) -> ActRequest {
    let g = Golden::load("tiny_pi0");
    let clutch = ClutchOptions {
        num_candidates: candidates,
        num_steps: steps,
        ..ClutchOptions::mode(ClutchMode::Always)
    };
    act_request(e, g.observation(0), clutch, NoiseSpec::Seed(seed))
}

/// A caller that leaves mid-batch takes its rows out; the others are answered.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_caller_gone_mid_batch_is_skipped_and_the_others_are_answered() {
    let e = engine("tiny_pi0", EngineConfig::default()).await;
    let before = e.stats().worker;
    let long = {
        let (e2, req) = (e.clone(), wide(&e, 32, 100, 1));
        tokio::spawn(async move { act(&e2, req, &Caller::default()).await })
    };
    let short: Vec<_> = (0..3)
        .map(|k| {
            let (e2, req) = (e.clone(), wide(&e, 4, 10, 10 + k));
            tokio::spawn(async move { act(&e2, req, &Caller::default()).await })
        })
        .collect();
    tokio::time::sleep(Duration::from_millis(300)).await;
    long.abort();
    for s in short {
        assert!(s.await.unwrap().is_ok());
    }
    let deadline = Instant::now() + Duration::from_secs(60);
    while e.stats().worker.skipped == before.skipped {
        assert!(
            Instant::now() < deadline,
            "the abandoned act was never skipped"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let after = e.stats().worker;
    assert_eq!(after.skipped, before.skipped + 1);
    assert_eq!(after.executed, before.executed + 3);
    assert_eq!(after.failed, before.failed);
}

/// A full queue refuses at once while a mixed load runs; everything admitted is answered.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_queue_refuses_at_once_under_a_mixed_load() {
    let e = engine(
        "tiny_pi0",
        EngineConfig {
            queue_capacity: 2,
            ..EngineConfig::default()
        },
    )
    .await;
    let mut tasks = Vec::new();
    for k in 0..12u64 {
        let steps = if k % 3 == 0 { 60 } else { 5 };
        let (e2, req) = (e.clone(), wide(&e, 2 + (k as usize % 3) * 6, steps, k));
        tasks.push(tokio::spawn(async move {
            let t = Instant::now();
            (act(&e2, req, &Caller::default()).await, t.elapsed())
        }));
    }
    let (mut ok, mut refused) = (0, 0);
    for t in tasks {
        match t.await.unwrap() {
            (Ok(_), _) => ok += 1,
            (Err(EngineError::ResourceExhausted(m)), took) => {
                assert!(m.contains("queue is full"), "{m}");
                assert!(
                    took < Duration::from_secs(5),
                    "refused at once, took {took:?}"
                );
                refused += 1;
            }
            (Err(other), _) => panic!("{other:?}"),
        }
    }
    assert!(refused > 0 && ok >= 2, "ok {ok}, refused {refused}");
    assert_eq!(e.stats().worker.executed as usize, ok, "{:?}", e.stats());
}

/// One caller keeps ALWAYS steps coming; another's NEVER steps are answered in between,
/// and the ALWAYS steps are answered too.
/// An Act by the default caller, and the iterations the model thread ran while it took
/// (`iterations` counts them from the iteration hook).
async fn iterations_of(
    e: &Engine,
    req: ActRequest,
    iterations: &std::sync::atomic::AtomicU64,
) -> Result<u64, EngineError> {
    let start = iterations.load(Ordering::SeqCst);
    act(e, req, &Caller::default()).await?;
    Ok(iterations.load(Ordering::SeqCst) - start)
}

/// The starvation bound (`docs/ARCHITECTURE.md#the-scheduler`): ready work is left out of at
/// most `max_wait_iterations` iterations in a row, so a request with S stages (its prefill
/// and each Euler step of its row groups, which step side by side) is answered within
/// S x (max_wait_iterations + 1) iterations of the model thread, plus one to be admitted and
/// one for the answer to arrive. Asserted here for a stream of 20-step NEVER steps beside a
/// caller flooding 16-candidate ALWAYS steps through a row budget of 4, and for the ALWAYS
/// steps themselves: base rows going first starves no deliberation past the bound.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn no_request_waits_past_the_starvation_bound_beside_a_flood_of_always() {
    let iterations = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let scheduler = SchedulerConfig {
        max_batch_rows: 4,
        ..SchedulerConfig::default()
    };
    let bound = |stages: u64| stages * (scheduler.max_wait_iterations as u64 + 1) + 2;
    let e = engine(
        "tiny_pi0",
        EngineConfig {
            scheduler,
            iteration_hook: Some({
                let iterations = Arc::clone(&iterations);
                IterationHook(Arc::new(move |n| iterations.store(n + 1, Ordering::SeqCst)))
            }),
            ..EngineConfig::default()
        },
    )
    .await;
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let flood = {
        let (e, stop, iterations) = (e.clone(), Arc::clone(&stop), Arc::clone(&iterations));
        tokio::spawn(async move {
            let mut took = Vec::new();
            let mut k = 0;
            while !stop.load(Ordering::Relaxed) {
                let req = wide(&e, 16, 10, k);
                took.push(iterations_of(&e, req, &iterations).await.unwrap());
                k += 1;
            }
            took
        })
    };
    let g = Golden::load("tiny_pi0");
    let mut never = Vec::new();
    for k in 0..6u64 {
        let req = act_request(
            &e,
            g.observation(0),
            ClutchOptions {
                num_steps: 20,
                ..ClutchOptions::mode(ClutchMode::Never)
            },
            NoiseSpec::Seed(k),
        );
        let took = iterations_of(&e, req, &iterations)
            .await
            .expect("NEVER answered beside the flood");
        never.push(took);
    }
    tokio::time::sleep(Duration::from_millis(200)).await;
    stop.store(true, Ordering::Relaxed);
    let always = tokio::time::timeout(Duration::from_secs(120), flood)
        .await
        .expect("the ALWAYS stream finishes")
        .unwrap();
    assert!(!always.is_empty(), "the ALWAYS stream was starved");
    // NEVER: a prefill and 20 steps; ALWAYS: a prefill and 10 steps of each group.
    let (never_bound, always_bound) = (bound(21), bound(11));
    eprintln!(
        "iterations per step: NEVER {never:?} (bound {never_bound}), ALWAYS {always:?} (bound {always_bound})"
    );
    assert!(
        never.iter().all(|&n| n <= never_bound),
        "NEVER steps took {never:?} iterations, the bound is {never_bound}"
    );
    assert!(
        always.iter().all(|&n| n <= always_bound),
        "ALWAYS steps took {always:?} iterations, the bound is {always_bound}"
    );
}

/// AUTO sheds a deliberation that cannot finish inside its deadline at the measured load
/// and answers its first chunk (NEVER's chunk for the seed); ALWAYS runs to its deadline.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn auto_sheds_a_deliberation_it_cannot_finish_in_time_and_always_never_does() {
    let (e, metrics) = engine_with_metrics("tiny_pi0").await;
    let g = Golden::load("tiny_pi0");
    let clutch = |mode, threshold| ClutchOptions {
        threshold,
        num_candidates: 32,
        num_steps: 40,
        ..ClutchOptions::mode(mode)
    };
    // The base rows alone: how long 40 steps take here, now (and the scheduler's costs).
    let t = Instant::now();
    let base = act_request(
        &e,
        g.observation(0),
        clutch(ClutchMode::Auto, Some(1e30)),
        NoiseSpec::Seed(3),
    );
    let untriggered = act(&e, base, &Caller::default()).await.unwrap();
    assert!(!untriggered.deliberation.triggered);
    let base_time = t.elapsed();
    // Room for the base rows (3x what they took), not for 30 more rows of 40 steps.
    let caller = Caller {
        deadline: Some(Instant::now() + base_time.mul_f64(3.0)),
        ..Caller::default()
    };
    let req = act_request(
        &e,
        g.observation(0),
        clutch(ClutchMode::Auto, Some(0.0)),
        NoiseSpec::Seed(3),
    );
    let shed = act(&e, req, &caller)
        .await
        .expect("answered, not DEADLINE_EXCEEDED");
    assert_eq!(shed.deliberation.shed, Some(Shed::Deadline));
    assert!(!shed.deliberation.triggered);
    assert_eq!(shed.deliberation.candidates, 1);
    assert_eq!(
        shed.chunk.values, untriggered.chunk.values,
        "the first chunk"
    );
    let text = metrics.render();
    assert!(
        text.contains("vla_attc_deliberations_shed_total{reason=\"deadline\"} 1"),
        "{text}"
    );
    // Without a deadline the same step deliberates.
    let req = act_request(
        &e,
        g.observation(0),
        clutch(ClutchMode::Auto, Some(0.0)),
        NoiseSpec::Seed(3),
    );
    let full = act(&e, req, &Caller::default()).await.unwrap();
    assert!(full.deliberation.triggered && full.deliberation.shed.is_none());
    // ALWAYS never sheds: it runs into its deadline instead.
    let caller = Caller {
        deadline: Some(Instant::now() + base_time.mul_f64(3.0)),
        ..Caller::default()
    };
    let req = act_request(
        &e,
        g.observation(0),
        clutch(ClutchMode::Always, None),
        NoiseSpec::Seed(3),
    );
    match act(&e, req, &caller).await {
        Err(EngineError::DeadlineExceeded(_)) => {}
        Ok(out) => assert!(out.deliberation.shed.is_none() && out.deliberation.triggered),
        Err(other) => panic!("{other:?}"),
    }
}

/// A step whose deadline is nearer than what it costs alone (its prefill and its Euler
/// steps at the rates measured) is answered DEADLINE_EXCEEDED before its prefill runs: the
/// model's time goes to answers someone will read.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_step_that_cannot_finish_in_time_is_refused_before_its_prefill() {
    let (e, metrics) = engine_with_metrics("tiny_pi0").await;
    let g = Golden::load("tiny_pi0");
    let never = || {
        let clutch = ClutchOptions {
            num_steps: 40,
            ..ClutchOptions::mode(ClutchMode::Never)
        };
        act_request(&e, g.observation(0), clutch, NoiseSpec::Seed(3))
    };
    let prefills = || {
        let text = metrics.render();
        let line = text
            .lines()
            .find(|l| l.starts_with("vla_attc_iteration_seconds_count{stage=\"prefill\"}"))
            .map(str::to_owned);
        line.expect("the prefill iteration count")
    };
    // The rates: one step alone, timed.
    let t = Instant::now();
    act(&e, never(), &Caller::default()).await.unwrap();
    let alone = t.elapsed();
    let before = prefills();
    let caller = Caller {
        deadline: Some(Instant::now() + alone.mul_f64(0.5)),
        ..Caller::default()
    };
    match act(&e, never(), &caller).await {
        Err(EngineError::DeadlineExceeded(_)) => {}
        other => panic!("{other:?}"),
    }
    assert_eq!(prefills(), before, "no prefill ran for the refused step");
    // With room for it, the same step runs.
    let caller = Caller {
        deadline: Some(Instant::now() + alone.mul_f64(20.0)),
        ..Caller::default()
    };
    act(&e, never(), &caller).await.expect("answered in time");
    assert_ne!(prefills(), before);
}

/// A hook that panics on the iterations where `armed` says so (`Always`: every one).
fn panicking_hook(armed: &Arc<std::sync::atomic::AtomicUsize>) -> IterationHook {
    let armed = Arc::clone(armed);
    IterationHook(Arc::new(move |_| {
        // usize::MAX: every iteration; n > 0: the next n.
        let left = armed.load(Ordering::SeqCst);
        if left > 0 {
            if left != usize::MAX {
                armed.fetch_sub(1, Ordering::SeqCst);
            }
            panic!("injected fault");
        }
    }))
}

/// A panic anywhere in an iteration (here: at its start, outside every model guard) fails
/// that iteration's requests with INTERNAL, is counted, and the scheduler goes on: the next
/// request is answered.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_panic_in_an_iteration_fails_its_requests_and_the_next_is_answered() {
    let armed = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let config = EngineConfig {
        iteration_hook: Some(panicking_hook(&armed)),
        ..EngineConfig::default()
    };
    let e = engine("tiny_pi0", config).await;
    let g = Golden::load("tiny_pi0");
    armed.store(1, Ordering::SeqCst);
    let err = act(&e, golden_never(&e, &g, 0), &Caller::default())
        .await
        .unwrap_err();
    assert!(
        matches!(&err, EngineError::Internal(m) if m.contains("injected fault")),
        "{err:?}"
    );
    let out = act(&e, golden_never(&e, &g, 0), &Caller::default())
        .await
        .expect("the request after the panic is answered");
    assert_eq!(out.chunk.count, 1);
    let stats = e.stats().worker;
    assert_eq!((stats.panicked, stats.failed), (1, 1));
    assert_eq!(e.model_thread_ended(), None);
}

/// A model thread whose iterations keep panicking ends after three in a row and says why;
/// calls then fail UNAVAILABLE and `vla_attc_model_up` reads 0.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_model_thread_that_keeps_panicking_ends_and_says_why() {
    let armed = Arc::new(std::sync::atomic::AtomicUsize::new(usize::MAX));
    let metrics = Metrics::new("");
    let config = EngineConfig {
        iteration_hook: Some(panicking_hook(&armed)),
        metrics: Arc::clone(&metrics),
        ..EngineConfig::default()
    };
    let e = engine("tiny_pi0", config).await;
    let g = Golden::load("tiny_pi0");
    assert!(metrics.render().contains("vla_attc_model_up 1"));
    for _ in 0..3 {
        let err = act(&e, golden_never(&e, &g, 0), &Caller::default())
            .await
            .unwrap_err();
        assert!(matches!(err, EngineError::Internal(_)), "{err:?}");
    }
    let why = tokio::time::timeout(Duration::from_secs(30), e.wait_model_thread_ended())
        .await
        .expect("the model thread ends");
    assert!(
        why.contains("3 scheduler iterations in a row panicked"),
        "{why}"
    );
    assert_eq!(e.model_thread_ended(), Some(why));
    let err = act(&e, golden_never(&e, &g, 0), &Caller::default())
        .await
        .unwrap_err();
    assert!(matches!(err, EngineError::Unavailable(_)), "{err:?}");
    assert!(metrics.render().contains("vla_attc_model_up 0"));
}

/// Fair shares between callers (`engine::share`): a caller keeping 24 NEVER steps in flight
/// gets the model in turns with a robot sending one at a time, instead of riding along in
/// every one of the robot's iterations. Counted in requests, not time: while the robot
/// takes 6 steps the flood (the same work per step) is answered about as often (7-16
/// times), not many times more (97 on the scheduler without shares).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flooding_caller_shares_the_model_in_turns_with_a_robot() {
    let e = engine("tiny_pi0", EngineConfig::default()).await;
    let g = Golden::load("tiny_pi0");
    let caller = |ip: [u8; 4]| Caller {
        peer: Some(ip.into()),
        ..Caller::default()
    };
    let never = |e: &Engine, seed: u64| {
        act_request(
            e,
            g.observation(0),
            ClutchOptions::mode(ClutchMode::Never),
            NoiseSpec::Seed(seed),
        )
    };
    let flood_answered = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let mut flood = Vec::new();
    for k in 0..24u64 {
        let (e, stop, answered) = (e.clone(), Arc::clone(&stop), Arc::clone(&flood_answered));
        let req = never(&e, k);
        flood.push(tokio::spawn(async move {
            while !stop.load(Ordering::Relaxed) {
                act(&e, req.clone(), &caller([10, 0, 0, 1])).await.unwrap();
                answered.fetch_add(1, Ordering::Relaxed);
            }
        }));
    }
    // Until the flood runs at full width.
    while flood_answered.load(Ordering::Relaxed) < 24 {
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let before = flood_answered.load(Ordering::Relaxed);
    for k in 0..6 {
        act(&e, never(&e, 100 + k), &caller([10, 0, 0, 2]))
            .await
            .expect("the robot is answered beside the flood");
    }
    let during = flood_answered.load(Ordering::Relaxed) - before;
    stop.store(true, Ordering::Relaxed);
    for t in flood {
        t.await.unwrap();
    }
    println!("the flood was answered {during} times while the robot took 6 steps");
    assert!(
        during <= 4 * 6,
        "the flood was answered {during} times while the robot took 6 steps: it rode along \
         in the robot's iterations instead of taking turns"
    );
}
