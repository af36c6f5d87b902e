//! The openpi websocket listener: `GET /healthz`, and a websocket on any other path whose
//! query string sets the connection's clutch (`?mode=auto&percentile=80&num_candidates=8`).
//!
//! Invariants:
//! - The first frame of a connection is the metadata (binary msgpack); a connection made
//!   while the model loads gets a text frame saying so and is closed (1013, try again).
//! - Lockstep: every frame gets exactly one answer, in the order the frames came: a binary
//!   msgpack response or a text frame with the error (also for a frame refused on receipt,
//!   which waits behind the answers owed before it); after an error the connection goes
//!   on. Observations sent before their predecessor's answer wait (at most
//!   [`MAX_PENDING`]; more get a text error each); with [`MAX_OWED`] answers owed the
//!   socket is not read until some are sent.
//! - A frame is walked before it is built ([`super::codec::check`], limits from
//!   [`super::observation::frame_limits`]), on the blocking pool; inference runs in a spawned task; the
//!   socket task keeps reading, so pings are answered while the model works. A closed
//!   connection abandons its step (the engine skips work whose caller is gone).
//! - With auth on, a websocket upgrade needs `Authorization: Api-Key <token>` (what
//!   openpi-client sends for `api_key`) or `Bearer <token>`, with the same tokens and
//!   identities as gRPC; `GET /healthz` stays open. With TLS files it serves wss.
//! - The port's HTTP limits are [`crate::telemetry::http::serve_limited`]'s: a session
//!   keeps its connection's slot under the cap until it ends.
//! - Shutdown: no new connections; each session (counted in the server's one
//!   [`InFlight`], so the grace covers it) answers the step in flight, answers each
//!   observation still waiting with [`SHUTTING_DOWN`], then closes with 1001 (going away).

use std::collections::{HashMap, VecDeque};
use std::net::SocketAddr;
use std::sync::{Arc, Mutex, OnceLock, PoisonError};
use std::time::{Duration, Instant};

use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::extract::{ConnectInfo, Query, State};
use axum::http::{HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Extension;
use rmpv::Value;
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::watch;
use tokio::task::JoinHandle;
use tokio_rustls::TlsAcceptor;

use super::clutch::ConnClutch;
use super::codec::{self, map};
use super::mapping::{Mapping, OpenpiOptions};
use super::names::OpenpiNames;
use super::observation::decode_observation;
use crate::auth::{
    credential, AuthTokens, Identity, Scheme, TlsError, TlsFiles, TLS_HANDSHAKE_TIMEOUT,
};
use crate::engine::types::Pick;
use crate::engine::{
    ActOutput, ActRequest, Caller, ChunkInput, Clutch, ClutchMode, Engine, EngineInfo, NoiseSpec,
    Observation, RtcStream, Selector, StreamRtc,
};
use crate::shutdown::InFlight;
use crate::telemetry::http::{serve_limited, ConnSlot, HttpLimits};
use crate::telemetry::Frontend;

/// Observations a connection may send ahead of its answers (waiting behind the step in
/// flight); more get a text error each, in order.
pub const MAX_PENDING: usize = 4;
/// Answers a connection may be owed (observations and refused frames) before its socket is
/// no longer read until some are sent: the memory a connection holds is bounded.
pub const MAX_OWED: usize = 4 * MAX_PENDING;

struct Shared {
    engine: Arc<OnceLock<Engine>>,
    options: OpenpiOptions,
    mapping: Mapping,
    shutdown: watch::Receiver<bool>,
    max_message_bytes: usize,
    auth: Option<Arc<AuthTokens>>,
    in_flight: InFlight,
}

/// Default connection cap of the openpi port: a fleet of robots per replica, each with a
/// connection or two, and probes of `GET /healthz`.
pub const DEFAULT_MAX_CONNECTIONS: usize = 256;

/// How the openpi endpoint runs.
#[derive(Debug, Clone)]
pub struct OpenpiServerOptions {
    /// Key mapping and preset.
    pub options: OpenpiOptions,
    /// Largest websocket message in bytes.
    pub max_message_bytes: usize,
    /// TLS (wss; with a client CA, mTLS); `None` serves plain ws.
    pub tls: Option<TlsFiles>,
    /// Accepted tokens (`Authorization: Api-Key <token>`, as openpi-client sends its
    /// `api_key`, or `Bearer <token>`); `None` turns auth off. `GET /healthz` stays open.
    pub auth: Option<Arc<AuthTokens>>,
    /// The port's HTTP limits (a websocket session counts under the connection cap until
    /// it closes); default: [`DEFAULT_MAX_CONNECTIONS`] and the default timeouts.
    pub limits: HttpLimits,
    /// Where open sessions are counted, so shutdown waits for them (the server's one set,
    /// shared with gRPC).
    pub in_flight: InFlight,
}

impl Default for OpenpiServerOptions {
    fn default() -> Self {
        OpenpiServerOptions {
            options: OpenpiOptions::default(),
            max_message_bytes: 16 << 20,
            tls: None,
            auth: None,
            limits: HttpLimits::with_max_connections(DEFAULT_MAX_CONNECTIONS),
            in_flight: InFlight::default(),
        }
    }
}

/// Why the openpi endpoint could not start.
#[derive(Debug, thiserror::Error)]
pub enum OpenpiServeError {
    #[error("openpi endpoint: {0}")]
    Tls(#[from] TlsError),
}

/// Serves the openpi protocol on `listener` until `shutdown` turns true; the task ends
/// once every connection and session has closed (sessions answer their step in flight).
pub fn serve(
    listener: TcpListener,
    opts: OpenpiServerOptions,
    engine: Arc<OnceLock<Engine>>,
    shutdown: watch::Receiver<bool>,
) -> Result<JoinHandle<std::io::Result<()>>, OpenpiServeError> {
    let OpenpiServerOptions {
        options,
        max_message_bytes,
        tls,
        auth,
        limits,
        in_flight,
    } = opts;
    let tls = tls.map(|files| files.server_config()).transpose()?;
    let mapping = options.mapping();
    let shared = Arc::new(Shared {
        engine,
        options,
        mapping,
        shutdown: shutdown.clone(),
        max_message_bytes,
        auth,
        in_flight,
    });
    let app = axum::Router::new()
        .route("/healthz", axum::routing::get(healthz))
        .fallback(upgrade)
        .with_state(shared);
    let mut stop = shutdown;
    let stopped = async move {
        crate::shutdown::begun(&mut stop).await;
    };
    Ok(tokio::spawn(async move {
        match tls {
            None => {
                serve_limited(
                    listener,
                    app,
                    limits,
                    |tcp, _| async move { Some(tcp) },
                    stopped,
                )
                .await
            }
            Some(config) => {
                // Handshakes run in each connection's task, bounded in time, so a slow or
                // silent client never holds up the others.
                let acceptor = TlsAcceptor::from(Arc::new(config));
                let handshake = move |tcp: TcpStream, peer: SocketAddr| {
                    let acceptor = acceptor.clone();
                    async move {
                        match tokio::time::timeout(TLS_HANDSHAKE_TIMEOUT, acceptor.accept(tcp))
                            .await
                        {
                            Ok(Ok(tls)) => Some(tls),
                            Ok(Err(e)) => {
                                tracing::debug!(%peer, "openpi TLS handshake failed: {e}");
                                None
                            }
                            Err(_) => {
                                tracing::debug!(%peer, "openpi TLS handshake timed out");
                                None
                            }
                        }
                    }
                };
                serve_limited(listener, app, limits, handshake, stopped).await
            }
        }
        Ok(())
    }))
}

/// The identity of a websocket upgrade's token; the HTTP refusal without a valid one.
fn authenticate(shared: &Shared, headers: &HeaderMap) -> Result<Option<Identity>, Response> {
    let Some(tokens) = &shared.auth else {
        return Ok(None);
    };
    let token = headers
        .get(axum::http::header::AUTHORIZATION)
        .and_then(|v| credential(v.as_bytes(), &[Scheme::ApiKey, Scheme::Bearer]));
    let refuse = |msg: &str| (StatusCode::UNAUTHORIZED, format!("{msg}\n")).into_response();
    match token {
        None => Err(refuse(
            "missing token: send `Authorization: Api-Key <token>` (openpi-client: api_key=...) \
             or `Authorization: Bearer <token>`",
        )),
        Some(t) => match tokens.verify(t) {
            Some(identity) => Ok(Some(identity)),
            None => Err(refuse("invalid token")),
        },
    }
}

async fn healthz(State(shared): State<Arc<Shared>>) -> Response {
    if *shared.shutdown.borrow() {
        (StatusCode::SERVICE_UNAVAILABLE, "shutting down\n").into_response()
    } else if let Some(why) = shared.engine.get().and_then(Engine::model_thread_ended) {
        // The model is broken; the server is on its way down (`cli::serve`).
        (
            StatusCode::SERVICE_UNAVAILABLE,
            format!("model stopped: {why}\n"),
        )
            .into_response()
    } else if shared.engine.get().is_some() {
        (StatusCode::OK, "OK\n").into_response()
    } else {
        (StatusCode::SERVICE_UNAVAILABLE, "loading\n").into_response()
    }
}

async fn upgrade(
    State(shared): State<Arc<Shared>>,
    Query(query): Query<HashMap<String, String>>,
    slot: Option<Extension<ConnSlot>>,
    peer: Option<Extension<ConnectInfo<SocketAddr>>>,
    headers: HeaderMap,
    ws: WebSocketUpgrade,
) -> Response {
    let identity = match authenticate(&shared, &headers) {
        Ok(identity) => identity,
        Err(refused) => return refused,
    };
    let caller = Caller {
        owner: identity.map(|i| i.0),
        peer: peer.map(|Extension(ConnectInfo(a))| a.ip()),
        ..Caller::of(Frontend::Openpi)
    };
    let max = shared.max_message_bytes;
    ws.max_message_size(max)
        .max_frame_size(max)
        .on_upgrade(move |socket| async move {
            // The session counts under the port's connection cap and in the server's
            // in-flight set (shutdown waits for it) until it ends.
            let _slot = slot;
            let _busy = shared.in_flight.enter();
            session(socket, shared, query, caller).await
        })
}

fn text(s: impl Into<String>) -> Message {
    let s: String = s.into();
    Message::Text(s.into())
}

async fn close(socket: &mut WebSocket, code: u16, reason: &str) {
    let _ = socket
        .send(Message::Close(Some(CloseFrame {
            code,
            reason: reason.to_string().into(),
        })))
        .await;
}

/// What a spawned step hands back: the response without `server_timing`, or the error.
struct Step {
    result: Result<Vec<(&'static str, Value)>, String>,
    infer: Duration,
    received: Instant,
}

async fn session(
    mut socket: WebSocket,
    shared: Arc<Shared>,
    query: HashMap<String, String>,
    caller: Caller,
) {
    let Some(engine) = shared.engine.get().cloned() else {
        let _ = socket
            .send(text(
                "the model is still loading; reconnect when GET /healthz answers 200",
            ))
            .await;
        close(&mut socket, 1013, "model loading").await;
        return;
    };
    let clutch = ConnClutch::from_query(&query).and_then(|c| {
        let valid = Clutch::new(c.options, &engine, &OpenpiNames::default())
            .map_err(|e| format!("{} error: {e}", e.kind()))?;
        Ok((valid, c.seed))
    });
    let (clutch, conn_seed) = match clutch {
        Ok(c) => c,
        Err(e) => {
            let _ = socket.send(text(e)).await;
            close(&mut socket, 1008, "bad query string").await;
            return;
        }
    };
    let meta = metadata(engine.info(), &clutch, &shared);
    let clutch = Arc::new((clutch, conn_seed));
    if socket
        .send(Message::Binary(codec::encode(&meta).into()))
        .await
        .is_err()
    {
        return;
    }
    tracing::debug!("openpi connection opened");
    let mut shutdown = shared.shutdown.clone();
    // Every frame received is owed one answer, sent in the order the frames came: an
    // observation waits for its step; a refused frame's error waits behind what came first.
    let mut owed: VecDeque<Owed> = VecDeque::new();
    let mut waiting = 0usize;
    let mut in_flight: Option<JoinHandle<Step>> = None;
    let mut prev_total: Option<Duration> = None;
    // The connection's last answer and step latencies, for `rtc/...` left to the server.
    let rtc = Arc::new(Mutex::new(RtcStream::default()));
    let mut closing = *shutdown.borrow();
    'session: loop {
        // With no step running, send what is owed up to the next observation and start it.
        while in_flight.is_none() {
            let Some(item) = owed.pop_front() else { break };
            let error = match item {
                Owed::Error(e) => e,
                Owed::Frame(_, _) if closing => {
                    waiting -= 1;
                    SHUTTING_DOWN.to_string()
                }
                Owed::Frame(frame, received) => {
                    waiting -= 1;
                    in_flight = Some(spawn_step(
                        engine.clone(),
                        Arc::clone(&shared),
                        Arc::clone(&clutch),
                        Arc::clone(&rtc),
                        caller.clone(),
                        frame,
                        received,
                    ));
                    break;
                }
            };
            if socket.send(text(error)).await.is_err() {
                break 'session;
            }
        }
        if closing && in_flight.is_none() {
            close(&mut socket, 1001, "server shutting down").await;
            return;
        }
        tokio::select! {
            changed = shutdown.changed(), if !closing => {
                if changed.is_err() || *shutdown.borrow() {
                    // The step in flight is answered; what waits gets SHUTTING_DOWN.
                    closing = true;
                }
            }
            step = async { in_flight.as_mut().expect("guarded").await }, if in_flight.is_some() => {
                in_flight = None;
                let msg = match step {
                    Ok(Step { result: Ok(mut entries), infer, received }) => {
                        let mut timing = vec![("infer_ms", Value::F64(ms(infer)))];
                        if let Some(prev) = prev_total {
                            timing.push(("prev_total_ms", Value::F64(ms(prev))));
                        }
                        entries.push(("server_timing", map(timing)));
                        let bytes = codec::encode(&map(entries));
                        let sent = socket.send(Message::Binary(bytes.into())).await;
                        prev_total = Some(received.elapsed());
                        sent
                    }
                    Ok(Step { result: Err(e), .. }) => socket.send(text(e)).await,
                    Err(e) => socket.send(text(format!("internal error: the step failed: {e}"))).await,
                };
                if msg.is_err() {
                    break;
                }
            }
            // At most MAX_OWED answers owed: then the socket is not read until some are
            // sent (TCP pushes back on a client that sends without reading).
            msg = socket.recv(), if owed.len() < MAX_OWED => match msg {
                Some(Ok(Message::Binary(frame))) => {
                    if waiting >= MAX_PENDING {
                        owed.push_back(Owed::Error(format!(
                            "too many observations ahead of their answers (at most {MAX_PENDING} \
                             waiting): the openpi protocol is lockstep, wait for each response"
                        )));
                    } else {
                        waiting += 1;
                        owed.push_back(Owed::Frame(frame, Instant::now()));
                    }
                }
                Some(Ok(Message::Text(_))) => owed.push_back(Owed::Error(
                    "expected a binary msgpack frame (an observation), got a text frame".into(),
                )),
                // Pings are answered by the websocket layer as it reads.
                Some(Ok(Message::Ping(_) | Message::Pong(_))) => {}
                Some(Ok(Message::Close(_))) | Some(Err(_)) | None => break,
            },
        }
    }
    // The client is gone: abandon the step (the engine skips work nobody will read).
    if let Some(task) = in_flight {
        task.abort();
    }
    tracing::debug!("openpi connection closed");
}

/// The answer owed to a frame, in the order frames came.
enum Owed {
    /// An observation waiting for its step, with when it was received.
    Frame(axum::body::Bytes, Instant),
    /// A frame refused on receipt.
    Error(String),
}

/// The answer of an observation that waited when shutdown began.
pub const SHUTTING_DOWN: &str =
    "server shutting down: this observation was not run; reconnect to another replica";

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1000.0
}

fn spawn_step(
    engine: Engine,
    shared: Arc<Shared>,
    clutch: Arc<(Clutch, Option<u64>)>,
    rtc: Arc<Mutex<RtcStream>>,
    caller: Caller,
    frame: axum::body::Bytes,
    received: Instant,
) -> JoinHandle<Step> {
    tokio::spawn(async move {
        let start = Instant::now();
        // Off the async workers: a big frame's walk and decode never stall other connections.
        let decoded = {
            let (engine, shared) = (engine.clone(), Arc::clone(&shared));
            tokio::task::spawn_blocking(move || {
                decode_observation(&frame, &shared.mapping, engine.info())
            })
            .await
        };
        let result = match decoded {
            Err(e) => Err(format!("internal error: decoding the frame failed: {e}")),
            Ok(Err(e)) => Err(format!("invalid observation: {e}")),
            Ok(Ok(d)) => {
                let (clutch, conn_seed) = *clutch;
                let noise = NoiseSpec::seed_or_random(d.seed.or(conn_seed));
                let info = engine.info();
                let stream = || rtc.lock().unwrap_or_else(PoisonError::into_inner);
                let guided = match d.rtc {
                    None => Ok((None, None)),
                    Some(o) => stream().resolve(o, info, &d.names).map(|r| match r {
                        StreamRtc::Guided(r) => (Some(r), None),
                        StreamRtc::Unguided(report) => (None, Some(report)),
                    }),
                };
                let req = guided.and_then(|(guided, unguided)| {
                    let obs = Observation::new(d.observation, info, &d.names)?;
                    let req = ActRequest::with(obs, clutch, noise, false, info, &d.names)?;
                    Ok((req.with_rtc(guided), unguided))
                });
                match req {
                    Err(e) => Err(format!("{} error: {e}", e.kind())),
                    Ok((req, unguided)) => match engine.act(req, &caller).await {
                        Ok(mut out) => {
                            if unguided.is_some() {
                                out.rtc = unguided;
                            }
                            let c = &out.chunk;
                            let chunk = ChunkInput {
                                horizon: c.horizon,
                                action_dim: c.action_dim,
                                values: c.chunk(0).to_vec(),
                            };
                            stream().answered(chunk, start.elapsed());
                            Ok(response(info, &out))
                        }
                        Err(e) => Err(format!("{} error: {e}", e.kind())),
                    },
                }
            }
        };
        Step {
            result,
            infer: start.elapsed(),
            received,
        }
    })
}

fn mode_str(m: ClutchMode) -> &'static str {
    m.as_str()
}

fn selector_str(s: Selector) -> &'static str {
    match s {
        Selector::Default => "default",
        Selector::Critic => "critic",
        Selector::Medoid => "medoid",
    }
}

fn opt_f32(v: Option<f32>) -> Value {
    v.map_or(Value::Nil, |v| Value::F64(f64::from(v)))
}

fn response(info: &EngineInfo, out: &ActOutput) -> Vec<(&'static str, Value)> {
    let c = &out.chunk;
    debug_assert_eq!(c.action_dim, info.policy.action_dim);
    let t = &out.timing;
    let us = |v: u64| Value::F64(v as f64 / 1000.0);
    let d = &out.deliberation;
    let mut fields = vec![
        (
            "actions",
            codec::f32_array(&[c.horizon, c.action_dim], c.chunk(0)),
        ),
        (
            "policy_timing",
            map(vec![
                ("infer_ms", us(t.total_us)),
                ("queue_ms", us(t.queue_us)),
                ("prefill_ms", us(t.prefill_us)),
                ("sample_ms", us(t.sample_us)),
                ("critic_ms", us(t.critic_us)),
            ]),
        ),
        (
            "deliberation",
            map(vec![
                ("triggered", Value::Boolean(d.triggered)),
                ("uncertainty", Value::F64(f64::from(d.uncertainty))),
                ("threshold", Value::F64(f64::from(d.threshold))),
                ("candidates", Value::from(d.candidates as u64)),
                ("rounds", Value::from(d.rounds as u64)),
                ("comparisons", Value::from(d.comparisons as u64)),
                ("winner", Value::from(d.winner as u64)),
                ("selector", Value::from(selector_str(d.selector))),
                ("shed", Value::from(d.shed.map_or("", |s| s.as_str()))),
            ]),
        ),
    ];
    if let Some(r) = &out.rtc {
        fields.push((
            "rtc",
            map(vec![
                ("guided", Value::Boolean(r.guided)),
                ("inference_delay", Value::from(r.inference_delay as u64)),
                ("execution_horizon", Value::from(r.execution_horizon as u64)),
                ("left_over", Value::from(r.left_over as u64)),
                ("reason", Value::from(r.reason.as_str())),
            ]),
        ));
    }
    fields
}

fn clutch_map(
    mode: ClutchMode,
    threshold: Option<f32>,
    percentile: Option<f32>,
    num_candidates: usize,
    num_steps: usize,
    selector: Selector,
    symmetric: bool,
) -> Value {
    map(vec![
        ("mode", Value::from(mode_str(mode))),
        ("threshold", opt_f32(threshold)),
        ("percentile", opt_f32(percentile)),
        ("num_candidates", Value::from(num_candidates as u64)),
        ("num_steps", Value::from(num_steps as u64)),
        ("selector", Value::from(selector_str(selector))),
        ("symmetric", Value::Boolean(symmetric)),
    ])
}

fn metadata(info: &EngineInfo, clutch: &Clutch, shared: &Shared) -> Value {
    let p = &info.policy;
    let d = &info.default_clutch;
    let strs = |v: &[String]| Value::Array(v.iter().map(|s| Value::from(s.as_str())).collect());
    let keys: Vec<String> = shared
        .mapping
        .cameras
        .iter()
        .map(|(k, _)| k.clone())
        .collect();
    map(vec![
        ("server", Value::from("vla-attc")),
        ("version", Value::from(env!("CARGO_PKG_VERSION"))),
        ("model_type", Value::from(p.kind.as_str())),
        ("cameras", strs(&p.cameras)),
        ("state_dim", Value::from(p.state_dim as u64)),
        ("action_dim", Value::from(p.action_dim as u64)),
        ("action_horizon", Value::from(p.horizon as u64)),
        ("horizon", Value::from(p.horizon as u64)),
        ("max_action_dim", Value::from(p.max_action_dim as u64)),
        ("default_steps", Value::from(p.default_steps as u64)),
        ("image_size", Value::from(p.image_size as u64)),
        ("critic_loaded", Value::Boolean(info.critic_loaded)),
        (
            "calibration_loaded",
            Value::Boolean(info.calibration_loaded),
        ),
        (
            "default_clutch",
            clutch_map(
                d.mode,
                d.threshold,
                d.percentile,
                d.num_candidates,
                d.num_steps,
                d.selector,
                d.symmetric,
            ),
        ),
        // What this connection gets, resolved: AUTO's threshold is the one in use.
        (
            "clutch",
            clutch_map(
                clutch.mode,
                clutch.threshold,
                None,
                clutch.candidates,
                clutch.steps,
                clutch.selector,
                matches!(clutch.pick, Pick::Critic { symmetric: true }),
            ),
        ),
        ("openpi_preset", Value::from(shared.options.preset.as_str())),
        (
            "observation_keys",
            map(vec![
                ("images", strs(&keys)),
                ("state", strs(&shared.mapping.state)),
                ("prompt", Value::from(shared.mapping.prompt.as_str())),
            ]),
        ),
    ])
}
