//! The `Control` stream and the per-call deadline, over real gRPC on a loopback port:
//! responses in order on concurrent streams, superseding under a burst, in-band step
//! errors, contexts released when the client goes away, shutdown ending streams after the
//! step in flight, and DEADLINE_EXCEEDED with the job skipped by the worker.

use std::net::SocketAddr;
use std::time::Duration;

use tokio::net::TcpListener;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;
use tonic::Code;
use vla_attc::cli::serve::{self as server, ServerConfig, ServerHandle};
use vla_attc::engine::EngineConfig;
use vla_attc::model::{LoadOptions, Policy};
use vla_attc::proto as pb;
use vla_attc::proto::policy_service_client::PolicyServiceClient;

mod common;
use common::serve::{channel, observation_with, tiny_checkpoint, wait_serving};

struct Server {
    handle: ServerHandle,
    addr: SocketAddr,
    _dir: tempfile::TempDir,
}

async fn start(config: ServerConfig) -> Server {
    let dir = tiny_checkpoint();
    let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
    let path = dir.path().to_path_buf();
    let handle = server::start(listener, config, move || {
        Policy::load(&path, &LoadOptions::default())
    })
    .await
    .expect("server start");
    let addr = handle.local_addr();
    wait_serving(addr).await;
    Server {
        handle,
        addr,
        _dir: dir,
    }
}

async fn client(addr: SocketAddr) -> PolicyServiceClient<Channel> {
    PolicyServiceClient::new(channel(addr).await)
}

/// A NEVER step with `sequence`.
fn step(info: &pb::ModelInfo, sequence: u64) -> pb::ActRequest {
    pb::ActRequest {
        observation: Some(observation_with(
            info,
            sequence as usize,
            "pick up the red cube",
        )),
        clutch: Some(pb::Clutch {
            mode: pb::ClutchMode::Never as i32,
            ..Default::default()
        }),
        seed: Some(sequence),
        noise: None,
        sequence,
        keep_context: false,
        rtc: None,
    }
}

/// A step that keeps the worker busy for a while (many candidates, many steps).
fn long_step(info: &pb::ModelInfo, sequence: u64) -> pb::ActRequest {
    pb::ActRequest {
        clutch: Some(pb::Clutch {
            mode: pb::ClutchMode::Always as i32,
            num_candidates: 8,
            num_steps: 20,
            selector: pb::Selector::Medoid as i32,
            ..Default::default()
        }),
        ..step(info, sequence)
    }
}

async fn info(addr: SocketAddr) -> pb::ModelInfo {
    client(addr)
        .await
        .get_info(pb::GetInfoRequest {})
        .await
        .expect("GetInfo")
        .into_inner()
}

/// Opens a Control stream; returns the request sender and the response stream.
async fn open(
    addr: SocketAddr,
) -> (
    mpsc::Sender<pb::ActRequest>,
    tonic::Streaming<pb::ActResponse>,
) {
    let (tx, rx) = mpsc::channel(64);
    let responses = client(addr)
        .await
        .control(ReceiverStream::new(rx))
        .await
        .expect("Control")
        .into_inner();
    (tx, responses)
}

async fn until(what: &str, mut cond: impl FnMut() -> bool) {
    let deadline = tokio::time::Instant::now() + Duration::from_secs(30);
    while !cond() {
        assert!(tokio::time::Instant::now() < deadline, "timed out: {what}");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn eight_concurrent_streams_answer_in_order() {
    let s = start(ServerConfig::default()).await;
    let i = info(s.addr).await;
    let mut robots = Vec::new();
    for r in 0..8u64 {
        let (addr, i) = (s.addr, i.clone());
        robots.push(tokio::spawn(async move {
            let (tx, mut rx) = open(addr).await;
            let mut chunks = Vec::new();
            for k in 1..=4u64 {
                let seq = r * 100 + k;
                tx.send(step(&i, seq)).await.expect("send");
                let resp = rx.message().await.expect("stream").expect("a response");
                assert_eq!(resp.sequence, seq, "robot {r}");
                assert!(resp.error.is_none(), "robot {r}: {:?}", resp.error);
                assert_eq!(resp.superseded, 0, "closed loop: nothing superseded");
                let chunk = resp.chunk.expect("chunk");
                assert_eq!(chunk.values.len() as u32, chunk.horizon * chunk.action_dim);
                chunks.push(chunk.values);
            }
            drop(tx);
            assert!(rx.message().await.expect("clean end").is_none());
            chunks
        }));
    }
    let mut all = Vec::new();
    for r in robots {
        all.push(r.await.expect("robot"));
    }
    // Same sequence (seed and image pattern) => the same chunk as a unary Act.
    let unary = client(s.addr)
        .await
        .act(step(&i, 3))
        .await
        .expect("Act")
        .into_inner();
    assert_eq!(all[0][2], unary.chunk.expect("chunk").values);
    s.handle.shutdown().await.expect("shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_burst_is_superseded_not_queued() {
    let s = start(ServerConfig::default()).await;
    let i = info(s.addr).await;
    let (tx, mut rx) = open(s.addr).await;
    // The first step is slow, so the rest of the burst piles up behind it.
    tx.send(long_step(&i, 1)).await.expect("send");
    let burst = 12u64;
    for k in 2..=burst {
        tx.send(step(&i, k)).await.expect("send");
    }
    drop(tx);
    let mut seqs = Vec::new();
    let mut superseded = 0;
    while let Some(resp) = rx.message().await.expect("stream") {
        assert!(resp.error.is_none(), "{:?}", resp.error);
        assert!(resp.superseded >= superseded, "the total never decreases");
        superseded = resp.superseded;
        seqs.push(resp.sequence);
    }
    assert!(seqs.windows(2).all(|w| w[0] < w[1]), "in order: {seqs:?}");
    assert_eq!(*seqs.last().unwrap(), burst, "the newest is always served");
    assert_eq!(
        seqs.len() as u64 + superseded,
        burst,
        "answered + superseded = sent: {seqs:?}, superseded {superseded}"
    );
    assert!(superseded >= 5, "the burst was superseded: {superseded}");
    s.handle.shutdown().await.expect("shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bad_step_is_answered_in_band_and_the_stream_goes_on() {
    let s = start(ServerConfig::default()).await;
    let i = info(s.addr).await;
    let (tx, mut rx) = open(s.addr).await;
    let mut bad = step(&i, 1);
    bad.observation.as_mut().unwrap().state[0] = f32::NAN;
    tx.send(bad).await.expect("send");
    let resp = rx.message().await.expect("stream").expect("response");
    assert_eq!(resp.sequence, 1);
    assert!(resp.chunk.is_none());
    let err = resp.error.expect("in-band error");
    assert_eq!(err.code, Code::InvalidArgument as i32);
    assert!(err.message.contains("observation.state"), "{}", err.message);
    tx.send(step(&i, 2)).await.expect("send");
    let resp = rx.message().await.expect("stream").expect("response");
    assert_eq!(resp.sequence, 2);
    assert!(resp.error.is_none() && resp.chunk.is_some());
    s.handle.shutdown().await.expect("shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_that_goes_away_frees_its_contexts() {
    let s = start(ServerConfig::default()).await;
    let engine = s.handle.engine().expect("engine");
    let i = info(s.addr).await;
    let (tx, mut rx) = open(s.addr).await;
    let mut ids = Vec::new();
    for k in 1..=3 {
        let mut req = step(&i, k);
        req.keep_context = true;
        tx.send(req).await.expect("send");
        let resp = rx.message().await.expect("stream").expect("response");
        assert_eq!(resp.context_id.len(), 32, "{resp:?}");
        ids.push(resp.context_id);
    }
    // A stream holds at most its two newest kept contexts; they serve Sample.
    until("oldest kept context released", || {
        engine.stats().contexts == 2
    })
    .await;
    let mut c = client(s.addr).await;
    let sample = |id: &str| pb::SampleRequest {
        context_id: id.into(),
        num_samples: 2,
        num_steps: 0,
        seed: Some(1),
        noise: None,
        rtc: None,
    };
    assert_eq!(
        c.sample(sample(&ids[0])).await.unwrap_err().code(),
        Code::NotFound
    );
    c.sample(sample(&ids[2]))
        .await
        .expect("newest kept context");

    // The robot disconnects while its step waits behind another robot's long one: the
    // step is skipped, never computed, and the contexts are freed at once.
    let before = engine.stats().worker;
    let mut busy = client(s.addr).await;
    let li = i.clone();
    let long = tokio::spawn(async move { busy.act(long_step(&li, 1)).await });
    until("the long job started", || {
        engine.stats().worker.executed > before.executed || engine.stats().queue_depth == 0
    })
    .await;
    tokio::time::sleep(Duration::from_millis(30)).await;
    tx.send(step(&i, 9)).await.expect("send");
    until("the step queued", || engine.stats().queue_depth == 1).await;
    drop((tx, rx));
    until("contexts freed", || engine.stats().contexts == 0).await;
    assert!(
        !long.is_finished(),
        "the long job was too short for this test"
    );
    long.await.expect("join").expect("long Act");
    until("the abandoned step skipped", || {
        engine.stats().worker.skipped == before.skipped + 1
    })
    .await;
    assert_eq!(engine.stats().worker.executed, before.executed + 1);
    assert_eq!(
        c.sample(sample(&ids[2])).await.unwrap_err().code(),
        Code::NotFound
    );
    s.handle.shutdown().await.expect("shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_finishes_the_step_in_flight_then_ends_the_stream() {
    let s = start(ServerConfig::default()).await;
    let i = info(s.addr).await;
    let (tx, mut rx) = open(s.addr).await;
    tx.send(long_step(&i, 7)).await.expect("send");
    let mut c = client(s.addr).await;
    tokio::time::sleep(Duration::from_millis(50)).await;
    let trigger = s.handle.shutdown_trigger();
    trigger.trigger();
    // New work is refused while the stream drains.
    let refused = c.act(step(&i, 8)).await.unwrap_err();
    assert_eq!(refused.code(), Code::Unavailable, "{refused:?}");
    let resp = rx
        .message()
        .await
        .expect("in-flight step")
        .expect("response");
    assert_eq!(resp.sequence, 7);
    assert!(resp.chunk.is_some() && resp.error.is_none());
    let end = rx.message().await.unwrap_err();
    assert_eq!(end.code(), Code::Unavailable, "{end:?}");
    drop(tx);
    s.handle.wait().await.expect("clean exit");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_short_deadline_is_deadline_exceeded_and_the_job_is_skipped() {
    let s = start(ServerConfig {
        engine: EngineConfig {
            queue_capacity: 4,
            ..EngineConfig::default()
        },
        ..ServerConfig::default()
    })
    .await;
    let engine = s.handle.engine().expect("engine");
    let i = info(s.addr).await;
    let before = engine.stats().worker;
    // A long job occupies the worker.
    let mut busy = client(s.addr).await;
    let li = i.clone();
    let long = tokio::spawn(async move { busy.act(long_step(&li, 1)).await });
    until("the long job started", || engine.stats().queue_depth == 0).await;
    tokio::time::sleep(Duration::from_millis(30)).await;

    let mut req = tonic::Request::new(step(&i, 2));
    req.set_timeout(Duration::from_millis(100));
    let err = client(s.addr).await.act(req).await.unwrap_err();
    assert_eq!(err.code(), Code::DeadlineExceeded, "{err:?}");
    assert!(err.message().contains("deadline"), "{}", err.message());
    assert!(
        !long.is_finished(),
        "the long job finished before the deadline; make it longer"
    );
    long.await.expect("join").expect("long Act");
    until("the expired job skipped", || {
        engine.stats().worker.skipped == before.skipped + 1
    })
    .await;
    let after = engine.stats().worker;
    assert_eq!(
        after.executed,
        before.executed + 1,
        "only the long job ran; the expired one was skipped"
    );
    // A generous deadline works.
    let mut req = tonic::Request::new(step(&i, 4));
    req.set_timeout(Duration::from_secs(60));
    client(s.addr)
        .await
        .act(req)
        .await
        .expect("Act within its deadline");
    s.handle.shutdown().await.expect("shutdown");
}

/// Real-time chunking on a stream: the first step with `rtc` has no previous answer and is
/// sampled unguided (and says so); the next one is guided by the chunk the stream was last
/// answered minus `executed_steps`, with the delay estimated from the stream's latencies
/// and the control period, and equals a unary Act given that left-over and delay
/// explicitly. With RTC, NEVER's chunk is still AUTO's first chunk.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_guides_by_its_last_answer_with_an_estimated_delay() {
    let s = start(ServerConfig::default()).await;
    let info = info(s.addr).await;
    let h = info.horizon;
    let stream_rtc = pb::Rtc {
        executed_steps: 3,
        control_period_s: 0.001,
        ..Default::default()
    };
    // The same observation and seed at every step; only the rtc differs.
    let with_rtc = |sequence: u64, rtc: pb::Rtc| {
        let mut r = step(&info, 1);
        r.seed = Some(7);
        r.rtc = Some(rtc);
        r.sequence = sequence;
        r
    };
    let (tx, mut rx) = open(s.addr).await;
    tx.send(with_rtc(1, stream_rtc.clone())).await.unwrap();
    let first = rx.message().await.unwrap().expect("first answer");
    assert!(first.error.is_none(), "{:?}", first.error);
    let r = first.rtc.expect("an rtc report");
    assert!(!r.guided && r.reason.contains("no previous chunk"), "{r:?}");
    let c1 = first.chunk.expect("chunk");

    tx.send(with_rtc(2, stream_rtc.clone())).await.unwrap();
    let second = rx.message().await.unwrap().expect("second answer");
    assert!(second.error.is_none(), "{:?}", second.error);
    let r = second.rtc.expect("an rtc report");
    assert!(r.guided, "{r:?}");
    assert_eq!(r.left_over, h - 3);
    // A step takes well over the 1 ms control period: the estimate is at least 1, and
    // never more than the left-over.
    assert!(
        (1..=h - 3).contains(&r.inference_delay),
        "d = {}",
        r.inference_delay
    );
    let guided = second.chunk.expect("chunk").values;
    assert_ne!(guided, c1.values, "the guidance changed nothing");

    // The same left-over and delay given explicitly to unary Act.
    let explicit = pb::Rtc {
        prev_chunk: Some(c1.clone()),
        inference_delay: Some(r.inference_delay),
        ..stream_rtc
    };
    let mut c = client(s.addr).await;
    let unary = c
        .act(with_rtc(3, explicit.clone()))
        .await
        .expect("Act")
        .into_inner();
    let u = unary.rtc.expect("report");
    assert!(u.guided && u.inference_delay == r.inference_delay);
    let unary = unary.chunk.expect("chunk").values;
    let off = unary
        .iter()
        .zip(&guided)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(off < 1e-5, "stream and unary RTC differ by {off}");

    // AUTO that does not deliberate answers NEVER's chunk, guided the same way.
    let auto = c
        .act(pb::ActRequest {
            clutch: Some(pb::Clutch {
                mode: pb::ClutchMode::Auto as i32,
                threshold: Some(f32::MAX),
                ..Default::default()
            }),
            ..with_rtc(4, explicit)
        })
        .await
        .expect("Act AUTO")
        .into_inner();
    assert!(!auto.deliberation.expect("deliberation").triggered);
    assert_eq!(auto.chunk.expect("chunk").values, unary);
    drop(tx);
    s.handle.shutdown().await.expect("shutdown");
}
