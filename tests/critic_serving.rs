//! Serving with a Relative Action Critic: a `make-tiny` checkpoint with a random critic
//! (`Critic::write_random`), through the engine and through gRPC.
//!
//! Every test starts its own engine or server, so the critic's counters it reads are its own.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::OnceLock;
use std::time::Duration;

use tokio::net::TcpListener;
use tonic::transport::Channel;

use vla_attc::cli::serve::{self as server, ServerConfig, ServerHandle};
use vla_attc::engine::error::EngineError;
use vla_attc::engine::{
    ActOutput, ActRequest, Caller, ClutchMode, ClutchOptions, CriticSource, Engine, EngineConfig,
    NoiseSpec, PlainNames, PrefillRequest, SampleRequest, Selector,
};
use vla_attc::model::critic::Critic;
use vla_attc::model::make_tiny::{write_checkpoint, MakeTinyOptions, Preset};
use vla_attc::model::{LoadOptions, Pixels, Policy, PolicyKind, RawImage, RawObservation};
use vla_attc::proto as pb;
use vla_attc::proto::policy_service_client::PolicyServiceClient;

struct Dirs {
    model: PathBuf,
    critic: PathBuf,
}

/// A tiny PI0 checkpoint and a random critic for it, written once per test binary.
fn dirs() -> &'static Dirs {
    static DIRS: OnceLock<Dirs> = OnceLock::new();
    DIRS.get_or_init(|| {
        let root = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("critic_serving");
        let model = root.join("model");
        let critic = root.join("critic");
        write_checkpoint(&MakeTinyOptions {
            kind: PolicyKind::Pi0,
            preset: Preset::Tiny,
            seed: 0,
            out: model.clone(),
        })
        .expect("make-tiny");
        let policy = Policy::load(&model, &LoadOptions::default()).expect("load");
        Critic::write_random(&policy, 32, 5, &critic).expect("critic");
        Dirs { model, critic }
    })
}

fn config(with_critic: bool) -> EngineConfig {
    EngineConfig {
        critic: with_critic.then(|| CriticSource::Dir(dirs().critic.clone())),
        ..EngineConfig::default()
    }
}

async fn engine(with_critic: bool) -> Engine {
    let model = dirs().model.clone();
    Engine::start(config(with_critic), move || {
        Policy::load(&model, &LoadOptions::default())
    })
    .await
    .expect("engine")
}

fn observation(engine: &Engine) -> RawObservation {
    let p = &engine.info().policy;
    RawObservation {
        images: p
            .cameras
            .iter()
            .enumerate()
            .map(|(k, camera)| RawImage {
                camera: camera.clone(),
                pixels: Pixels::Rgb8 {
                    height: 16,
                    width: 16,
                    data: (0..16 * 16 * 3)
                        .map(|i| ((i * 5 + k * 17) % 256) as u8)
                        .collect(),
                },
            })
            .collect(),
        state: (0..p.state_dim).map(|i| 0.2 * i as f32 - 0.5).collect(),
        instruction: "stack the blocks".into(),
        token_ids: vec![],
    }
}

/// One Act's clutch and its seed.
struct Opts {
    clutch: ClutchOptions,
    seed: u64,
}

fn opts(mode: ClutchMode, seed: u64, n: usize, selector: Selector) -> Opts {
    Opts {
        clutch: ClutchOptions {
            num_candidates: n,
            selector,
            ..ClutchOptions::mode(mode)
        },
        seed,
    }
}

/// An in-process Act on the test observation, through the engine's request constructor.
async fn act(e: &Engine, o: Opts) -> Result<ActOutput, EngineError> {
    let req = ActRequest::new(
        observation(e),
        o.clutch,
        NoiseSpec::Seed(o.seed),
        false,
        e,
        &PlainNames,
    )?;
    e.act(req, &Caller::default()).await
}

/// (a) A loaded critic leaves the base policy bit-identical: NEVER, and AUTO's untriggered
/// chunk, equal those of a server without a critic for the same seed.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_loaded_critic_leaves_the_policy_bit_identical() {
    let (plain, with) = (engine(false).await, engine(true).await);
    assert!(!plain.info().critic_loaded && with.info().critic_loaded);
    assert_eq!(with.info().default_clutch.selector, Selector::Critic);
    assert_eq!(plain.info().default_clutch.selector, Selector::Medoid);
    for seed in [3u64, 11] {
        let never = |e: Engine| async move {
            act(&e, opts(ClutchMode::Never, seed, 0, Selector::Default))
                .await
                .expect("NEVER")
        };
        let (a, b) = (never(plain.clone()).await, never(with.clone()).await);
        assert_eq!(a.chunk.values, b.chunk.values, "seed {seed}: NEVER differs");

        let auto = |e: Engine| async move {
            let mut o = opts(ClutchMode::Auto, seed, 8, Selector::Default);
            o.clutch.threshold = Some(1e30);
            act(&e, o).await.expect("AUTO")
        };
        let (x, y) = (auto(plain.clone()).await, auto(with.clone()).await);
        assert!(!x.deliberation.triggered && !y.deliberation.triggered);
        assert_eq!(x.deliberation.uncertainty, y.deliberation.uncertainty);
        assert_eq!(x.chunk.values, y.chunk.values, "seed {seed}: AUTO differs");
        assert_eq!(
            x.chunk.values, a.chunk.values,
            "AUTO's first chunk is NEVER's"
        );
        assert_eq!(y.timing.critic_us, 0);
    }
}

/// (b) The CRITIC tournament: ceil(log2 N) rounds, N-1 comparisons, one critic context
/// build per Act; the winner is candidate `winner` of a plain Sample with the same seed.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn act_always_with_the_critic_runs_the_tournament() {
    let e = engine(true).await;
    for (n, rounds, comparisons, selector, symmetric) in [
        (16usize, 4usize, 15usize, Selector::Critic, false),
        (5, 3, 4, Selector::Critic, true),
        (5, 3, 4, Selector::Default, false),
    ] {
        let before = e.stats().worker.critic_context_builds;
        let mut o = opts(ClutchMode::Always, 9, n, selector);
        o.clutch.symmetric = symmetric;
        let out = act(&e, o).await.expect("ALWAYS CRITIC");
        let d = out.deliberation;
        assert!(d.triggered);
        assert_eq!(d.selector, Selector::Critic);
        assert_eq!(
            (d.candidates, d.rounds, d.comparisons),
            (n, rounds, comparisons)
        );
        assert!(d.winner < n, "{d:?}");
        assert!(out.timing.critic_us > 0, "{:?}", out.timing);
        assert_eq!(
            e.stats().worker.critic_context_builds,
            before + 1,
            "one critic context per Act"
        );

        let req = PrefillRequest::new(observation(&e), e.info(), &PlainNames).expect("valid");
        let ctx = e
            .prefill(req, &Caller::default())
            .await
            .expect("prefill")
            .context_id;
        let req = SampleRequest::new(ctx, n, 0, NoiseSpec::Seed(9), e.info(), &PlainNames)
            .expect("valid");
        let s = e.sample(req, &Caller::default()).await.expect("sample");
        assert_eq!(s.chunks.chunk(d.winner), out.chunk.values.as_slice());
    }
    // MEDOID stays available with a critic loaded.
    let out = act(&e, opts(ClutchMode::Always, 9, 5, Selector::Medoid))
        .await
        .expect("ALWAYS MEDOID");
    assert_eq!(out.deliberation.selector, Selector::Medoid);
    assert_eq!(
        (out.deliberation.rounds, out.deliberation.comparisons),
        (0, 0)
    );
    assert_eq!(out.timing.critic_us, 0);
}

/// (d) Without a critic, an explicit CRITIC selector stays FAILED_PRECONDITION, as does
/// Compare; a bad critic directory fails the start with the loader's message.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_a_critic_critic_work_is_a_failed_precondition() {
    let e = engine(false).await;
    let err = act(&e, opts(ClutchMode::Always, 1, 4, Selector::Critic))
        .await
        .unwrap_err();
    assert!(matches!(err, EngineError::FailedPrecondition(_)), "{err:?}");

    let bad = tempfile::tempdir().expect("tempdir");
    std::fs::copy(
        dirs().critic.join("config.json"),
        bad.path().join("config.json"),
    )
    .expect("copy");
    let model = dirs().model.clone();
    let cfg = EngineConfig {
        critic: Some(CriticSource::Dir(bad.path().to_path_buf())),
        ..EngineConfig::default()
    };
    let err = Engine::start(cfg, move || Policy::load(&model, &LoadOptions::default()))
        .await
        .err()
        .expect("a critic without weights must fail the start");
    let msg = err.to_string();
    assert!(
        msg.contains("critic") && msg.contains("model.safetensors"),
        "{msg}"
    );
}

/// A gRPC server with the random critic, a client of it and its GetInfo (asked until it
/// serves).
async fn serve() -> (ServerHandle, PolicyServiceClient<Channel>, pb::ModelInfo) {
    let model = dirs().model.clone();
    let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
    let handle = server::start(
        listener,
        ServerConfig {
            engine: config(true),
            ..ServerConfig::default()
        },
        move || Policy::load(&model, &LoadOptions::default()),
    )
    .await
    .expect("server");
    let addr: SocketAddr = handle.local_addr();
    let channel = Channel::from_shared(format!("http://{addr}"))
        .expect("uri")
        .connect()
        .await
        .expect("connect");
    let mut client = PolicyServiceClient::new(channel);
    let deadline = tokio::time::Instant::now() + Duration::from_secs(300);
    loop {
        if let Ok(info) = client.get_info(pb::GetInfoRequest {}).await {
            return (handle, client, info.into_inner());
        }
        assert!(tokio::time::Instant::now() < deadline, "never served");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

fn pb_observation(i: &pb::ModelInfo) -> pb::Observation {
    pb::Observation {
        images: i
            .cameras
            .iter()
            .map(|camera| pb::Image {
                camera: camera.clone(),
                height: 16,
                width: 16,
                pixels: Some(pb::image::Pixels::Rgb8(
                    (0..16 * 16 * 3).map(|k| (k % 251) as u8).collect(),
                )),
            })
            .collect(),
        state: (0..i.state_dim).map(|k| 0.1 * k as f32).collect(),
        instruction: "open the drawer".into(),
        token_ids: vec![],
    }
}

/// An Act on the test observation: `mode` with `num_candidates` (0 = default), `seed`, and
/// whether the server keeps the context.
fn act_request(
    i: &pb::ModelInfo,
    mode: pb::ClutchMode,
    num_candidates: u32,
    seed: u64,
    keep_context: bool,
) -> pb::ActRequest {
    pb::ActRequest {
        keep_context,
        observation: Some(pb_observation(i)),
        clutch: Some(pb::Clutch {
            mode: mode as i32,
            num_candidates,
            ..Default::default()
        }),
        seed: Some(seed),
        noise: None,
        sequence: 1,
        rtc: None,
    }
}

fn pair(a: &pb::Chunk, b: &pb::Chunk) -> pb::ChunkPair {
    pb::ChunkPair {
        a: Some(a.clone()),
        b: Some(b.clone()),
    }
}

/// Three pairs `(a_k, b_k)` of the chunks Sample draws on a Prefill's context, and the
/// same pairs the other way round: the context id and both lists.
async fn sampled_pairs(
    c: &mut PolicyServiceClient<Channel>,
    i: &pb::ModelInfo,
) -> (String, Vec<pb::ChunkPair>, Vec<pb::ChunkPair>) {
    let ctx = c
        .prefill(pb::PrefillRequest {
            observation: Some(pb_observation(i)),
        })
        .await
        .expect("Prefill")
        .into_inner()
        .context_id;
    let chunks = c
        .sample(pb::SampleRequest {
            context_id: ctx.clone(),
            num_samples: 6,
            num_steps: 0,
            seed: Some(4),
            noise: None,
            rtc: None,
        })
        .await
        .expect("Sample")
        .into_inner()
        .chunks;
    let forward = (0..3).map(|k| pair(&chunks[k], &chunks[k + 3])).collect();
    let backward = (0..3).map(|k| pair(&chunks[k + 3], &chunks[k])).collect();
    (ctx, forward, backward)
}

fn compare(pairs: Vec<pb::ChunkPair>, symmetric: bool, id: &str) -> pb::CompareRequest {
    pb::CompareRequest {
        context_id: id.into(),
        pairs,
        symmetric,
    }
}

async fn probabilities(c: &mut PolicyServiceClient<Channel>, req: pb::CompareRequest) -> Vec<f32> {
    c.compare(req).await.expect("Compare").into_inner().p
}

/// Compare over gRPC: each pair of a batch is judged as it is alone, the symmetric critic's
/// two directions sum to one, and every Compare on one context shares one critic context.
/// (Its input rules are `tests/validation.rs`'s.)
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn compare_judges_each_pair_as_alone_on_one_critic_context() {
    let (handle, mut c, i) = serve().await;
    let engine = handle.engine().expect("engine");
    let (ctx, forward, backward) = sampled_pairs(&mut c, &i).await;
    let builds = engine.stats().worker.critic_context_builds;
    for symmetric in [false, true] {
        let p = probabilities(&mut c, compare(forward.clone(), symmetric, &ctx)).await;
        assert_eq!(p.len(), 3);
        assert!(p.iter().all(|p| (0.0..=1.0).contains(p)), "{p:?}");
        for (k, pk) in p.iter().enumerate() {
            let one = probabilities(&mut c, compare(vec![forward[k].clone()], symmetric, &ctx));
            let one = one.await;
            assert!((one[0] - pk).abs() < 1e-6, "pair {k}: {} vs {pk}", one[0]);
        }
        if symmetric {
            let q = probabilities(&mut c, compare(backward.clone(), true, &ctx)).await;
            for k in 0..3 {
                assert_eq!(p[k] + q[k], 1.0, "pair {k}: {} + {}", p[k], q[k]);
            }
        }
    }
    assert_eq!(
        engine.stats().worker.critic_context_builds,
        builds + 1,
        "every Compare on one context shares one critic context"
    );
    handle.shutdown().await.expect("shutdown");
}

/// A NEVER Act that keeps its context keeps the critic's features too (a NEVER step that
/// does not keep it skips them): Compare on it answers as on the Prefill's context of the
/// same observation.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_never_act_that_keeps_its_context_can_be_compared_on() {
    let (handle, mut c, i) = serve().await;
    let (ctx, forward, _) = sampled_pairs(&mut c, &i).await;
    let on_prefill = probabilities(&mut c, compare(forward.clone(), false, &ctx)).await;
    let kept = c
        .act(act_request(&i, pb::ClutchMode::Never, 0, 1, true))
        .await
        .expect("Act NEVER keeping its context")
        .into_inner()
        .context_id;
    assert!(!kept.is_empty());
    let on_kept = probabilities(&mut c, compare(forward, false, &kept)).await;
    assert_eq!(on_kept.len(), on_prefill.len());
    for (k, (x, y)) in on_prefill.iter().zip(&on_kept).enumerate() {
        assert!((x - y).abs() < 1e-6, "pair {k}: {x} vs {y}");
    }
    handle.shutdown().await.expect("shutdown");
}

/// With a critic loaded, GetInfo's default selector is the critic, and an Act with
/// SELECTOR_DEFAULT plays its tournament.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_default_selector_is_the_critic_tournament_when_a_critic_is_loaded() {
    let (handle, mut c, i) = serve().await;
    assert!(i.critic_loaded);
    assert_eq!(
        i.default_clutch.as_ref().map(|d| d.selector),
        Some(pb::Selector::Critic as i32)
    );
    let a = c
        .act(act_request(&i, pb::ClutchMode::Always, 4, 2, false))
        .await
        .expect("Act")
        .into_inner();
    let d = a.deliberation.expect("deliberation");
    assert_eq!(d.selector, pb::Selector::Critic as i32);
    assert_eq!((d.rounds, d.comparisons), (2, 3));
    assert!(a.timing.expect("timing").critic_us > 0);
    handle.shutdown().await.expect("shutdown");
}
