//! Input validation over gRPC (`docs/API.md#status-codes`, `docs/API.md#limits`): one real server (a `make-tiny`
//! PI0 checkpoint with a random critic, so Compare is served), a table with one case per
//! rule, each expecting its status code and a message naming the field and the rule.
//!
//! While the bad cases run, a neighbour on its own connection keeps sending good Acts,
//! all of which must succeed; after the table the server still answers good requests.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use tokio::net::TcpListener;
use tonic::transport::Channel;
use tonic::{Code, Status};

use vla_attc::cli::serve::{self as server, ServerConfig, ServerHandle};
use vla_attc::engine::{CriticSource, EngineConfig};
use vla_attc::model::make_tiny::{write_checkpoint, MakeTinyOptions, Preset};
use vla_attc::model::{LoadOptions, Policy, PolicyKind};
use vla_attc::proto as pb;
use vla_attc::proto::policy_service_client::PolicyServiceClient;

type Client = PolicyServiceClient<Channel>;

/// The server's message size limit (`ServerConfig::default()`).
const MAX_MESSAGE_BYTES: usize = 16 << 20;

fn model_dir() -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("validation_model");
    write_checkpoint(&MakeTinyOptions {
        kind: PolicyKind::Pi0,
        preset: Preset::Tiny,
        seed: 0,
        out: dir.clone(),
    })
    .expect("make-tiny");
    dir
}

async fn serve() -> (ServerHandle, SocketAddr) {
    let model = model_dir();
    let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
    let handle = server::start(
        listener,
        ServerConfig {
            engine: EngineConfig {
                critic: Some(CriticSource::Random {
                    d_model: 32,
                    seed: 0,
                }),
                ..EngineConfig::default()
            },
            ..ServerConfig::default()
        },
        move || Policy::load(&model, &LoadOptions::default()),
    )
    .await
    .expect("server");
    let addr = handle.local_addr();
    (handle, addr)
}

async fn client(addr: SocketAddr) -> Client {
    let channel = Channel::from_shared(format!("http://{addr}"))
        .expect("uri")
        .connect()
        .await
        .expect("connect");
    let mut c = PolicyServiceClient::new(channel)
        .max_encoding_message_size(usize::MAX)
        .max_decoding_message_size(usize::MAX);
    let deadline = tokio::time::Instant::now() + Duration::from_secs(300);
    while c.get_info(pb::GetInfoRequest {}).await.is_err() {
        assert!(tokio::time::Instant::now() < deadline, "never served");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    c
}

fn rgb8(camera: &str, side: u32, k: usize) -> pb::Image {
    pb::Image {
        camera: camera.into(),
        height: side,
        width: side,
        pixels: Some(pb::image::Pixels::Rgb8(
            (0..(side * side * 3) as usize)
                .map(|i| ((i * 7 + k * 31) % 256) as u8)
                .collect(),
        )),
    }
}

/// A good observation: every camera, 16x16 RGB8.
fn observation(i: &pb::ModelInfo) -> pb::Observation {
    pb::Observation {
        images: i
            .cameras
            .iter()
            .enumerate()
            .map(|(k, c)| rgb8(c, 16, k))
            .collect(),
        state: (0..i.state_dim).map(|k| 0.1 * k as f32 - 0.3).collect(),
        instruction: "pick up the cube".into(),
        token_ids: vec![],
    }
}

fn never() -> pb::Clutch {
    pb::Clutch {
        mode: pb::ClutchMode::Never as i32,
        ..Default::default()
    }
}

fn act_req(obs: pb::Observation, clutch: pb::Clutch, noise: Option<pb::Noise>) -> pb::ActRequest {
    pb::ActRequest {
        observation: Some(obs),
        clutch: Some(clutch),
        seed: Some(7),
        noise,
        sequence: 1,
        keep_context: false,
        rtc: None,
    }
}

fn noise(count: u32, horizon: u32, dim: u32, len: usize) -> pb::Noise {
    pb::Noise {
        count,
        horizon,
        dim,
        values: (0..len).map(|k| ((k % 13) as f32 - 6.0) / 6.0).collect(),
    }
}

fn chunk(i: &pb::ModelInfo) -> pb::Chunk {
    pb::Chunk {
        horizon: i.horizon,
        action_dim: i.action_dim,
        values: (0..(i.horizon * i.action_dim) as usize)
            .map(|k| (k % 5) as f32 * 0.1)
            .collect(),
    }
}

fn png(w: u32, h: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, 7]));
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
        .expect("png");
    out
}

/// One request to one RPC.
enum Call {
    Prefill(pb::PrefillRequest),
    Sample(pb::SampleRequest),
    Compare(pb::CompareRequest),
    Act(pb::ActRequest),
    Release(pb::ReleaseRequest),
}

impl Call {
    fn rpc(&self) -> &'static str {
        match self {
            Call::Prefill(_) => "Prefill",
            Call::Sample(_) => "Sample",
            Call::Compare(_) => "Compare",
            Call::Act(_) => "Act",
            Call::Release(_) => "Release",
        }
    }

    async fn send(self, c: &mut Client) -> Result<(), Status> {
        match self {
            Call::Prefill(r) => c.prefill(r).await.map(drop),
            Call::Sample(r) => c.sample(r).await.map(drop),
            Call::Compare(r) => c.compare(r).await.map(drop),
            Call::Act(r) => c.act(r).await.map(drop),
            Call::Release(r) => c.release(r).await.map(drop),
        }
    }
}

/// One validation rule: the request breaking it, the code, and two substrings of the
/// message: `field` (the field's path in the request, followed by `:` for field rules)
/// and `rule` (what it must satisfy).
struct Case {
    name: &'static str,
    call: Call,
    code: Code,
    field: String,
    rule: String,
}

fn case(name: &'static str, call: Call, code: Code, field: &str, rule: &str) -> Case {
    Case {
        name,
        call,
        code,
        field: field.to_string(),
        rule: rule.to_string(),
    }
}

/// `INVALID_ARGUMENT` naming `field` (the message starts `field: `).
fn bad(name: &'static str, call: Call, field: &str, rule: &str) -> Case {
    case(
        name,
        call,
        Code::InvalidArgument,
        &format!("{field}: "),
        rule,
    )
}

/// The table: one case per rule. `ctx` is a live context, `released` a released one.
fn cases(i: &pb::ModelInfo, ctx: &str, released: &str) -> Vec<Case> {
    let cams = &i.cameras;
    let (h, ad, md) = (i.horizon, i.action_dim, i.max_action_dim);
    let hd = (h * md) as usize;
    let good = || observation(i);
    let obs_with = |f: &dyn Fn(&mut pb::Observation)| {
        let mut o = good();
        f(&mut o);
        o
    };
    let prefill = |o: pb::Observation| {
        Call::Prefill(pb::PrefillRequest {
            observation: Some(o),
        })
    };
    let act = |o: pb::Observation| Call::Act(act_req(o, never(), None));
    let act_clutch = |c: pb::Clutch| Call::Act(act_req(good(), c, None));
    let act_noise = |c: pb::Clutch, n: pb::Noise| Call::Act(act_req(good(), c, Some(n)));
    let image0 =
        |f: &dyn Fn(&mut pb::Image)| obs_with(&|o: &mut pb::Observation| f(&mut o.images[0]));
    let encoded0 = |data: Vec<u8>, height: u32, width: u32| {
        image0(&|im: &mut pb::Image| {
            im.height = height;
            im.width = width;
            im.pixels = Some(pb::image::Pixels::Encoded(data.clone()));
        })
    };
    let sample = |ctx: &str, n: u32, steps: u32, noise: Option<pb::Noise>| {
        Call::Sample(pb::SampleRequest {
            context_id: ctx.into(),
            num_samples: n,
            num_steps: steps,
            seed: Some(3),
            noise,
            rtc: None,
        })
    };
    // A good rtc: 10 steps of the previous chunk, d = 2.
    let prev = |steps: u32, dim: u32| pb::Chunk {
        horizon: steps,
        action_dim: dim,
        values: (0..steps * dim).map(|k| (k % 7) as f32 * 0.05).collect(),
    };
    let rtc_with = |f: &dyn Fn(&mut pb::Rtc)| {
        let mut r = pb::Rtc {
            prev_chunk: Some(prev(10, ad)),
            inference_delay: Some(2),
            ..Default::default()
        };
        f(&mut r);
        r
    };
    let sample_rtc = |ctx: &str, rtc: pb::Rtc| {
        Call::Sample(pb::SampleRequest {
            context_id: ctx.into(),
            num_samples: 1,
            num_steps: 0,
            seed: Some(3),
            noise: None,
            rtc: Some(rtc),
        })
    };
    let act_rtc = |rtc: pb::Rtc| {
        let mut r = act_req(good(), never(), None);
        r.rtc = Some(rtc);
        Call::Act(r)
    };
    let compare = |ctx: &str, pairs: Vec<pb::ChunkPair>| {
        Call::Compare(pb::CompareRequest {
            context_id: ctx.into(),
            pairs,
            symmetric: false,
        })
    };
    let pair = |a: Option<pb::Chunk>, b: Option<pb::Chunk>| pb::ChunkPair { a, b };
    let good_pair = || pair(Some(chunk(i)), Some(chunk(i)));
    let chunk_with = |f: &dyn Fn(&mut pb::Chunk)| {
        let mut c = chunk(i);
        f(&mut c);
        c
    };
    // The header (through the first IDAT chunk's start) survives, the pixels do not.
    let mut truncated_png = png(8, 8);
    let idat = truncated_png
        .windows(4)
        .position(|w| w == b"IDAT")
        .expect("IDAT");
    truncated_png.truncate(idat + 4 + 3);
    // A PNG header declaring 4096x2048 (the default budget's 8 Mi pixels alone).
    let mut big_png_header = png(4096, 2048);
    big_png_header.truncate(64);
    let unknown_ctx = "0123456789abcdef0123456789abcdef";
    let vocab = i.vocab_size;

    vec![
        // --- Observation (Prefill and Act share the rules) ---
        bad(
            "observation missing",
            Call::Prefill(pb::PrefillRequest { observation: None }),
            "observation",
            "is required",
        ),
        bad(
            "no images",
            prefill(obs_with(&|o| o.images.clear())),
            "observation.images",
            "at least one image is required",
        ),
        bad(
            "unknown camera",
            act(obs_with(&|o| o.images[0].camera = "no_such_camera".into())),
            "observation.images[0].camera",
            "unknown camera \"no_such_camera\"",
        ),
        bad(
            "camera with the checkpoint's long prefix",
            prefill(obs_with(&|o| {
                o.images[0].camera = format!("observation.images.{}", cams[0])
            })),
            "observation.images[0].camera",
            "unknown camera",
        ),
        bad(
            "duplicate camera",
            prefill(obs_with(&|o| o.images.push(rgb8(&cams[0], 16, 9)))),
            &format!("observation.images[{}].camera", cams.len()),
            "more than once",
        ),
        bad(
            "pixels oneof missing",
            act(image0(&|im| im.pixels = None)),
            "observation.images[0].pixels",
            "one of rgb8 or encoded is required",
        ),
        bad(
            "rgb8 height 0",
            prefill(image0(&|im| {
                im.height = 0;
                im.pixels = Some(pb::image::Pixels::Rgb8(vec![]));
            })),
            "observation.images[0].height",
            "must be in 1..=4096, got 0",
        ),
        bad(
            "rgb8 height 4097",
            act(image0(&|im| im.height = 4097)),
            "observation.images[0].height",
            "must be in 1..=4096, got 4097",
        ),
        bad(
            "rgb8 width 0",
            act(image0(&|im| {
                im.width = 0;
                im.pixels = Some(pb::image::Pixels::Rgb8(vec![]));
            })),
            "observation.images[0].width",
            "must be in 1..=4096, got 0",
        ),
        bad(
            "rgb8 width 4097",
            prefill(image0(&|im| im.width = 4097)),
            "observation.images[0].width",
            "must be in 1..=4096, got 4097",
        ),
        bad(
            "rgb8 byte count mismatch",
            act(image0(&|im| {
                im.pixels = Some(pb::image::Pixels::Rgb8(vec![0; 16 * 16 * 3 - 1]))
            })),
            "observation.images[0].rgb8",
            "must hold height*width*3 = 16*16*3 = 768 bytes, got 767",
        ),
        bad(
            "encoded bytes that are no image",
            prefill(encoded0(b"definitely not a picture".to_vec(), 0, 0)),
            "observation.images[0].encoded",
            "must be a JPEG or PNG file",
        ),
        bad(
            "encoded GIF",
            act(encoded0(
                b"GIF89a\x01\x00\x01\x00\x00\x00\x00;".to_vec(),
                0,
                0,
            )),
            "observation.images[0].encoded",
            "must be a JPEG or PNG file",
        ),
        bad(
            "encoded PNG with a good header and no pixels (fails at decode)",
            act(encoded0(truncated_png, 0, 0)),
            "observation.images[0].encoded",
            "cannot decode as PNG or JPEG",
        ),
        bad(
            "encoded PNG wider than 4096",
            prefill(encoded0(png(4097, 1), 0, 0)),
            "observation.images[0].encoded",
            "image sides must be in 1..=4096, got 4097x1",
        ),
        bad(
            "images past the request's decoded-pixels budget together",
            prefill(obs_with(&|o| {
                o.images[1].height = 2048;
                o.images[1].width = 4096;
                o.images[1].pixels = Some(pb::image::Pixels::Encoded(big_png_header.clone()));
            })),
            "observation.images[1].encoded",
            "decode to 8388864 pixels, over the request's budget of 8388608 decoded pixels",
        ),
        bad(
            "encoded PNG whose declared height lies",
            prefill(encoded0(png(8, 6), 7, 0)),
            "observation.images[0].height",
            "must be 0 or the encoded image's height 6, got 7",
        ),
        bad(
            "encoded PNG whose declared width lies",
            act(encoded0(png(8, 6), 6, 9)),
            "observation.images[0].width",
            "must be 0 or the encoded image's width 8, got 9",
        ),
        bad(
            "state too short",
            prefill(obs_with(&|o| {
                o.state.pop();
            })),
            "observation.state",
            &format!("must hold state_dim = {} values", i.state_dim),
        ),
        bad(
            "state too long",
            act(obs_with(&|o| o.state.push(0.0))),
            "observation.state",
            &format!("got {}", i.state_dim + 1),
        ),
        bad(
            "NaN state",
            act(obs_with(&|o| o.state[1] = f32::NAN)),
            "observation.state[1]",
            "must be finite",
        ),
        bad(
            "inf state",
            prefill(obs_with(&|o| o.state[0] = f32::NEG_INFINITY)),
            "observation.state[0]",
            "must be finite",
        ),
        bad(
            "state that normalizes to inf (fails at preprocess)",
            act(obs_with(&|o| o.state.fill(-f32::MAX))),
            "observation.state[0]",
            "normalizes to a non-finite value",
        ),
        bad(
            "instruction over 4096 bytes",
            prefill(obs_with(&|o| o.instruction = "é".repeat(2049))),
            "observation.instruction",
            "must be at most 4096 bytes, got 4098",
        ),
        bad(
            "token id at the vocabulary size",
            act(obs_with(&|o| o.token_ids = vec![1, vocab, 2])),
            "observation.token_ids[1]",
            &format!("must be below the vocabulary size {vocab}, got {vocab}"),
        ),
        bad(
            "more token ids than the limit (their length is checked first)",
            prefill(obs_with(&|o| o.token_ids = vec![u32::MAX; 4097])),
            "observation.token_ids",
            "must hold at most 4096 ids, got 4097",
        ),
        bad(
            "token id u32::MAX",
            prefill(obs_with(&|o| o.token_ids = vec![u32::MAX])),
            "observation.token_ids[0]",
            "must be below the vocabulary size",
        ),
        // --- Clutch ---
        bad(
            "unknown clutch mode",
            act_clutch(pb::Clutch { mode: 7, ..never() }),
            "clutch.mode",
            "must be a ClutchMode value (0..=2), got 7",
        ),
        bad(
            "unknown selector",
            act_clutch(pb::Clutch {
                selector: -1,
                ..never()
            }),
            "clutch.selector",
            "must be a Selector value (0..=2), got -1",
        ),
        bad(
            "negative threshold",
            act_clutch(pb::Clutch {
                threshold: Some(-0.5),
                ..never()
            }),
            "clutch.threshold",
            "must be finite and >= 0, got -0.5",
        ),
        bad(
            "NaN threshold",
            act_clutch(pb::Clutch {
                mode: pb::ClutchMode::Auto as i32,
                threshold: Some(f32::NAN),
                ..never()
            }),
            "clutch.threshold",
            "must be finite and >= 0, got NaN",
        ),
        bad(
            "inf threshold",
            act_clutch(pb::Clutch {
                mode: pb::ClutchMode::Auto as i32,
                threshold: Some(f32::INFINITY),
                ..never()
            }),
            "clutch.threshold",
            "must be finite and >= 0, got inf",
        ),
        bad(
            "percentile -1",
            act_clutch(pb::Clutch {
                percentile: Some(-1.0),
                ..never()
            }),
            "clutch.percentile",
            "must be in 0..=100, got -1",
        ),
        bad(
            "percentile 101",
            act_clutch(pb::Clutch {
                mode: pb::ClutchMode::Auto as i32,
                percentile: Some(101.0),
                ..never()
            }),
            "clutch.percentile",
            "must be in 0..=100, got 101",
        ),
        bad(
            "percentile NaN",
            act_clutch(pb::Clutch {
                percentile: Some(f32::NAN),
                ..never()
            }),
            "clutch.percentile",
            "must be in 0..=100, got NaN",
        ),
        bad(
            "one candidate",
            act_clutch(pb::Clutch {
                mode: pb::ClutchMode::Always as i32,
                num_candidates: 1,
                ..never()
            }),
            "clutch.num_candidates",
            "must be in 2..=64 (0 = default), got 1",
        ),
        bad(
            "65 candidates",
            act_clutch(pb::Clutch {
                mode: pb::ClutchMode::Always as i32,
                num_candidates: 65,
                ..never()
            }),
            "clutch.num_candidates",
            "must be in 2..=64 (0 = default), got 65",
        ),
        bad(
            "absurd candidate count",
            act_clutch(pb::Clutch {
                num_candidates: u32::MAX,
                ..never()
            }),
            "clutch.num_candidates",
            "got 4294967295",
        ),
        bad(
            "101 steps",
            act_clutch(pb::Clutch {
                num_steps: 101,
                ..never()
            }),
            "clutch.num_steps",
            "must be in 1..=100 (0 = default), got 101",
        ),
        case(
            "AUTO with no threshold and no calibration",
            act_clutch(pb::Clutch {
                mode: pb::ClutchMode::Auto as i32,
                ..never()
            }),
            Code::FailedPrecondition,
            "AUTO",
            "calibration",
        ),
        case(
            "a percentile with no calibration",
            act_clutch(pb::Clutch {
                mode: pb::ClutchMode::Auto as i32,
                percentile: Some(50.0),
                ..never()
            }),
            Code::FailedPrecondition,
            "clutch.percentile",
            "needs a calibration",
        ),
        // --- Explicit noise on Act: [count, horizon, max_action_dim] ---
        bad(
            "noise count 2 in NEVER",
            act_noise(never(), noise(2, h, md, 2 * hd)),
            "noise.count",
            "must equal 1 (one sample in mode NEVER) = 1, got 2",
        ),
        bad(
            "noise count differs from num_candidates",
            act_noise(
                pb::Clutch {
                    mode: pb::ClutchMode::Always as i32,
                    num_candidates: 4,
                    ..never()
                },
                noise(3, h, md, 3 * hd),
            ),
            "noise.count",
            "must equal clutch.num_candidates (the candidates) = 4, got 3",
        ),
        bad(
            "noise count differs from the default candidates",
            act_noise(
                pb::Clutch {
                    mode: pb::ClutchMode::Always as i32,
                    ..never()
                },
                noise(2, h, md, 2 * hd),
            ),
            "noise.count",
            "(the candidates) = 16, got 2",
        ),
        bad(
            "noise horizon",
            act_noise(never(), noise(1, h + 1, md, ((h + 1) * md) as usize)),
            "noise.horizon",
            &format!("must equal the model's horizon {h}, got {}", h + 1),
        ),
        bad(
            "noise dim is action_dim, not max_action_dim",
            act_noise(never(), noise(1, h, ad, (h * ad) as usize)),
            "noise.dim",
            &format!("must equal max_action_dim {md}, got {ad}"),
        ),
        bad(
            "noise value count",
            act_noise(never(), noise(1, h, md, hd + 1)),
            "noise.values",
            &format!("= {hd} values, got {}", hd + 1),
        ),
        bad(
            "NaN in noise",
            act_noise(never(), {
                let mut n = noise(1, h, md, hd);
                n.values[5] = f32::NAN;
                n
            }),
            "noise.values[5]",
            "must be finite",
        ),
        // --- Sample ---
        bad(
            "zero samples",
            sample(ctx, 0, 0, None),
            "num_samples",
            "must be in 1..=64, got 0",
        ),
        bad(
            "65 samples",
            sample(ctx, 65, 0, None),
            "num_samples",
            "must be in 1..=64, got 65",
        ),
        bad(
            "101 sample steps",
            sample(ctx, 2, 101, None),
            "num_steps",
            "must be in 1..=100 (0 = default), got 101",
        ),
        bad(
            "sample noise count differs from num_samples",
            sample(ctx, 2, 0, Some(noise(3, h, md, 3 * hd))),
            "noise.count",
            "must equal num_samples = 2, got 3",
        ),
        bad(
            "inf in sample noise",
            sample(
                ctx,
                1,
                0,
                Some({
                    let mut n = noise(1, h, md, hd);
                    n.values[hd - 1] = f32::INFINITY;
                    n
                }),
            ),
            &format!("noise.values[{}]", hd - 1),
            "must be finite",
        ),
        bad(
            "empty context id",
            sample("", 2, 0, None),
            "context_id",
            "is required",
        ),
        bad(
            "context id over 64 bytes",
            sample(&"a".repeat(65), 2, 0, None),
            "context_id",
            "must be at most 64 bytes, got 65",
        ),
        case(
            "unknown context id",
            sample(unknown_ctx, 2, 0, None),
            Code::NotFound,
            "context_id: ",
            "unknown, expired or released",
        ),
        case(
            "released context id",
            sample(released, 2, 0, None),
            Code::NotFound,
            "context_id: ",
            released,
        ),
        // --- Compare (chunks are [horizon, action_dim], real units) ---
        bad(
            "no pairs",
            compare(ctx, vec![]),
            "pairs",
            "must hold 1..=256 pairs, got 0",
        ),
        bad(
            "257 pairs",
            compare(ctx, (0..257).map(|_| good_pair()).collect()),
            "pairs",
            "must hold 1..=256 pairs, got 257",
        ),
        bad(
            "pair without b",
            compare(ctx, vec![good_pair(), pair(Some(chunk(i)), None)]),
            "pairs[1].b",
            "is required",
        ),
        bad(
            "chunk with the wrong horizon",
            compare(
                ctx,
                vec![pair(
                    Some(chunk_with(&|c| c.horizon = h - 1)),
                    Some(chunk(i)),
                )],
            ),
            "pairs[0].a.horizon",
            &format!("must be the model's horizon {h}, got {}", h - 1),
        ),
        bad(
            "chunk padded to max_action_dim",
            compare(
                ctx,
                vec![pair(
                    Some(chunk_with(&|c| {
                        c.action_dim = md;
                        c.values = vec![0.0; hd];
                    })),
                    Some(chunk(i)),
                )],
            ),
            "pairs[0].a.action_dim",
            &format!("must be the model's action_dim {ad}, got {md}"),
        ),
        bad(
            "chunk with a short value list",
            compare(
                ctx,
                vec![pair(
                    Some(chunk(i)),
                    Some(chunk_with(&|c| {
                        c.values.pop();
                    })),
                )],
            ),
            "pairs[0].b.values",
            &format!("must hold horizon*action_dim = {h}*{ad}"),
        ),
        bad(
            "NaN in a chunk",
            compare(
                ctx,
                vec![
                    good_pair(),
                    pair(
                        Some(chunk(i)),
                        Some(chunk_with(&|c| c.values[4] = f32::NAN)),
                    ),
                ],
            ),
            "pairs[1].b.values",
            "must be finite, got NaN at index 4",
        ),
        bad(
            "a and b of different shapes",
            compare(
                ctx,
                vec![pair(
                    Some(chunk(i)),
                    Some(chunk_with(&|c| {
                        c.horizon = h / 2;
                        c.values.truncate(((h / 2) * ad) as usize);
                    })),
                )],
            ),
            "pairs[0].b.horizon",
            "must be the model's horizon",
        ),
        bad(
            "compare with an empty context id",
            compare("", vec![good_pair()]),
            "context_id",
            "is required",
        ),
        case(
            "compare on an unknown context",
            compare(unknown_ctx, vec![good_pair()]),
            Code::NotFound,
            "context_id: ",
            unknown_ctx,
        ),
        // --- Real-time chunking (Sample and Act share the rules) ---
        bad(
            "rtc prev_chunk of 0 steps",
            sample_rtc(
                ctx,
                rtc_with(&|r| {
                    r.prev_chunk = Some(pb::Chunk {
                        horizon: 0,
                        action_dim: ad,
                        values: vec![0.5; ad as usize],
                    })
                }),
            ),
            "rtc.prev_chunk.horizon",
            &format!("must be in 1..={h}"),
        ),
        bad(
            "rtc prev_chunk longer than the horizon",
            sample_rtc(ctx, rtc_with(&|r| r.prev_chunk = Some(prev(h + 1, ad)))),
            "rtc.prev_chunk.horizon",
            &format!("must be in 1..={h}"),
        ),
        bad(
            "rtc prev_chunk of the wrong action_dim",
            act_rtc(rtc_with(&|r| r.prev_chunk = Some(prev(10, ad + 1)))),
            "rtc.prev_chunk.action_dim",
            "must be the model's action_dim",
        ),
        bad(
            "rtc prev_chunk with a NaN",
            sample_rtc(
                ctx,
                rtc_with(&|r| {
                    r.prev_chunk.as_mut().unwrap().values[5] = f32::NAN;
                }),
            ),
            "rtc.prev_chunk.values",
            "must be finite, got NaN at index 5",
        ),
        bad(
            "rtc inference_delay past the left-over",
            act_rtc(rtc_with(&|r| r.inference_delay = Some(11))),
            "rtc.inference_delay",
            "must be at most the left-over's 10 steps",
        ),
        bad(
            "rtc max_guidance_weight of 0",
            sample_rtc(ctx, rtc_with(&|r| r.max_guidance_weight = Some(0.0))),
            "rtc.max_guidance_weight",
            "must be finite and > 0",
        ),
        bad(
            "rtc max_guidance_weight not finite",
            act_rtc(rtc_with(&|r| r.max_guidance_weight = Some(f32::NAN))),
            "rtc.max_guidance_weight",
            "must be finite and > 0",
        ),
        bad(
            "rtc control_period_s negative",
            act_rtc(rtc_with(&|r| r.control_period_s = -1.0)),
            "rtc.control_period_s",
            "must be finite and >= 0",
        ),
        bad(
            "rtc unknown schedule",
            sample_rtc(ctx, rtc_with(&|r| r.schedule = 9)),
            "rtc.schedule",
            "must be an RtcSchedule value (0..=3), got 9",
        ),
        bad(
            "rtc executed_steps past the previous chunk",
            act_rtc(rtc_with(&|r| r.executed_steps = 10)),
            "rtc.executed_steps",
            "must be below the previous chunk's 10 steps",
        ),
        bad(
            "rtc without prev_chunk on unary Sample",
            sample_rtc(ctx, rtc_with(&|r| r.prev_chunk = None)),
            "rtc.prev_chunk",
            "is required",
        ),
        bad(
            "rtc without prev_chunk on unary Act",
            act_rtc(rtc_with(&|r| r.prev_chunk = None)),
            "rtc.prev_chunk",
            "is required",
        ),
        // --- Release ---
        bad(
            "release with an empty context id",
            Call::Release(pb::ReleaseRequest {
                context_id: String::new(),
            }),
            "context_id",
            "is required",
        ),
        case(
            "release of an unknown context",
            Call::Release(pb::ReleaseRequest {
                context_id: unknown_ctx.into(),
            }),
            Code::NotFound,
            "context_id: ",
            "no context",
        ),
        // --- Message size: refused by tonic's decoder before validation ---
        case(
            "message over the 16 MiB limit",
            prefill(image0(&|im| {
                im.height = 4096;
                im.width = 4096;
                im.pixels = Some(pb::image::Pixels::Rgb8(vec![0; MAX_MESSAGE_BYTES + 1]));
            })),
            Code::OutOfRange,
            "message length too large",
            &format!("the limit is: {MAX_MESSAGE_BYTES} bytes"),
        ),
    ]
}

async fn good_act(c: &mut Client, i: &pb::ModelInfo, seed: u64) -> Result<pb::ActResponse, Status> {
    let mut req = act_req(observation(i), never(), None);
    req.seed = Some(seed);
    req.sequence = seed;
    c.act(req).await.map(tonic::Response::into_inner)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_rule_answers_its_code_naming_the_field_and_neighbours_are_unharmed() {
    let (handle, addr) = serve().await;
    let mut c = client(addr).await;
    let i = c
        .get_info(pb::GetInfoRequest {})
        .await
        .expect("GetInfo")
        .into_inner();
    assert!(i.critic_loaded, "the server must have a critic for Compare");
    assert!(!i.calibration_loaded);
    assert_eq!(i.max_message_bytes as usize, MAX_MESSAGE_BYTES);

    let prefill = |c: &mut Client| {
        let req = pb::PrefillRequest {
            observation: Some(observation(&i)),
        };
        let mut c = c.clone();
        async move {
            c.prefill(req)
                .await
                .expect("Prefill")
                .into_inner()
                .context_id
        }
    };
    let ctx = prefill(&mut c).await;
    let released = prefill(&mut c).await;
    c.release(pb::ReleaseRequest {
        context_id: released.clone(),
    })
    .await
    .expect("Release");

    // The neighbour: its own connection, good Acts until the table is done.
    let stop = Arc::new(AtomicBool::new(false));
    let neighbour = {
        let stop = Arc::clone(&stop);
        let i = i.clone();
        let mut n = client(addr).await;
        tokio::spawn(async move {
            let mut served = 0u64;
            let mut seed = 100u64;
            while !stop.load(Ordering::Relaxed) {
                let out = good_act(&mut n, &i, seed)
                    .await
                    .unwrap_or_else(|e| panic!("neighbour Act {seed} failed: {e:?}"));
                assert_eq!(out.sequence, seed, "neighbour Act {seed}: sequence");
                assert_eq!(
                    out.chunk.as_ref().map(|c| c.values.len()),
                    Some((i.horizon * i.action_dim) as usize),
                    "neighbour Act {seed}: chunk"
                );
                served += 1;
                seed += 1;
            }
            served
        })
    };
    // A Control-stream neighbour: one open session streaming good observations closed
    // loop while the table runs; every response in order and none an error.
    let session = {
        let stop = Arc::clone(&stop);
        let i = i.clone();
        let mut n = client(addr).await;
        tokio::spawn(async move {
            let (tx, rx) = tokio::sync::mpsc::channel(4);
            let mut responses = n
                .control(tokio_stream::wrappers::ReceiverStream::new(rx))
                .await
                .expect("Control")
                .into_inner();
            let mut served = 0u64;
            let mut seq = 1000u64;
            while !stop.load(Ordering::Relaxed) {
                let mut req = act_req(observation(&i), never(), None);
                req.sequence = seq;
                tx.send(req).await.expect("send");
                let r = responses
                    .message()
                    .await
                    .unwrap_or_else(|e| panic!("Control step {seq}: stream error {e:?}"))
                    .expect("the stream ended early");
                assert_eq!(r.sequence, seq, "Control step {seq}: order");
                assert!(r.error.is_none(), "Control step {seq}: {:?}", r.error);
                assert!(r.chunk.is_some(), "Control step {seq}: chunk");
                served += 1;
                seq += 1;
            }
            drop(tx);
            assert!(responses.message().await.expect("clean end").is_none());
            served
        })
    };

    let cases = cases(&i, &ctx, &released);
    assert!(cases.len() >= 30, "only {} cases", cases.len());
    let mut failures = Vec::new();
    for Case {
        name,
        call,
        code,
        field,
        rule,
    } in cases
    {
        let rpc = call.rpc();
        match call.send(&mut c).await {
            Ok(()) => failures.push(format!("[{name}] {rpc}: succeeded, expected {code:?}")),
            Err(s) => {
                if s.code() != code {
                    failures.push(format!(
                        "[{name}] {rpc}: code {:?}, expected {code:?}: {}",
                        s.code(),
                        s.message()
                    ));
                } else if !s.message().contains(&field) || !s.message().contains(&rule) {
                    failures.push(format!(
                        "[{name}] {rpc}: message {:?} must contain {field:?} and {rule:?}",
                        s.message()
                    ));
                }
            }
        }
    }
    assert!(
        failures.is_empty(),
        "{} case(s) failed:\n{}",
        failures.len(),
        failures.join("\n")
    );

    // After all of them the server still answers good requests, on the same connection.
    let out = good_act(&mut c, &i, 1)
        .await
        .expect("good Act after the table");
    assert_eq!(out.sequence, 1);
    let s = c
        .sample(pb::SampleRequest {
            context_id: ctx.clone(),
            num_samples: 2,
            num_steps: 0,
            seed: Some(5),
            noise: None,
            rtc: None,
        })
        .await
        .expect("good Sample after the table")
        .into_inner();
    assert_eq!(s.chunks.len(), 2);
    let p = c
        .compare(pb::CompareRequest {
            context_id: ctx.clone(),
            pairs: vec![pb::ChunkPair {
                a: Some(s.chunks[0].clone()),
                b: Some(s.chunks[1].clone()),
            }],
            symmetric: true,
        })
        .await
        .expect("good Compare after the table")
        .into_inner();
    assert_eq!(p.p.len(), 1);
    assert!(p.p[0].is_finite() && (0.0..=1.0).contains(&p.p[0]));
    c.release(pb::ReleaseRequest { context_id: ctx })
        .await
        .expect("good Release after the table");

    stop.store(true, Ordering::Relaxed);
    let served = neighbour.await.expect("the neighbour panicked");
    assert!(served > 0, "the neighbour never got an Act served");
    let steps = session.await.expect("the Control neighbour panicked");
    assert!(steps > 0, "the Control neighbour was never served");

    handle.shutdown().await.expect("shutdown");
}
