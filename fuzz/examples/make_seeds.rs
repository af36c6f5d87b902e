//! Writes the seed corpus: a few valid requests per target, encoded with prost.
//!
//! `cargo run --manifest-path fuzz/Cargo.toml --example make_seeds` (from the repository
//! root; a plain, uninstrumented build). Files go to `fuzz/corpus/<target>/seed_*`.

use std::io::Cursor;
use std::path::Path;

use prost::Message;
use vla_attc::proto as pb;

fn png(w: u32, h: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([(x * 40) as u8, (y * 50) as u8, 128])
    });
    let mut out = Vec::new();
    img.write_to(&mut Cursor::new(&mut out), image::ImageFormat::Png)
        .unwrap();
    out
}

fn jpeg(w: u32, h: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([(x * 30) as u8, 200, (y * 20) as u8])
    });
    let mut out = Vec::new();
    img.write_to(&mut Cursor::new(&mut out), image::ImageFormat::Jpeg)
        .unwrap();
    out
}

fn rgb8(camera: &str, h: u32, w: u32) -> pb::Image {
    pb::Image {
        camera: camera.into(),
        height: h,
        width: w,
        pixels: Some(pb::image::Pixels::Rgb8(
            (0..h * w * 3).map(|i| (i * 7) as u8).collect(),
        )),
    }
}

fn encoded(camera: &str, data: Vec<u8>, h: u32, w: u32) -> pb::Image {
    pb::Image {
        camera: camera.into(),
        height: h,
        width: w,
        pixels: Some(pb::image::Pixels::Encoded(data)),
    }
}

fn observation(images: Vec<pb::Image>) -> pb::Observation {
    pb::Observation {
        images,
        state: vec![0.1, -0.2, 0.3, 0.0, 1.5, -1.0, 0.05, 0.9],
        instruction: "pick up the black bowl and place it on the plate".into(),
        token_ids: vec![],
    }
}

fn noise(count: u32) -> pb::Noise {
    pb::Noise {
        count,
        horizon: 50,
        dim: 32,
        values: (0..count * 50 * 32)
            .map(|i| ((i % 17) as f32 - 8.0) / 4.0)
            .collect(),
    }
}

fn chunk() -> pb::Chunk {
    pb::Chunk {
        horizon: 50,
        action_dim: 7,
        values: (0..350).map(|i| (i % 11) as f32 / 10.0).collect(),
    }
}

fn write(dir: &Path, name: &str, bytes: &[u8]) {
    std::fs::create_dir_all(dir).unwrap();
    let path = dir.join(format!("seed_{name}"));
    std::fs::write(&path, bytes).unwrap();
    println!("{} ({} bytes)", path.display(), bytes.len());
}

fn main() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("corpus");

    let act = root.join("act_request");
    let never = pb::Clutch {
        mode: pb::ClutchMode::Never as i32,
        ..Default::default()
    };
    write(
        &act,
        "never_rgb8",
        &pb::ActRequest {
            observation: Some(observation(vec![rgb8("base_0_rgb", 4, 6)])),
            clutch: Some(never),
            seed: Some(7),
            noise: None,
            sequence: 1,
            keep_context: false,
            rtc: None,
        }
        .encode_to_vec(),
    );
    let mut obs = observation(vec![
        encoded("base_0_rgb", png(8, 5), 5, 8),
        rgb8("left_wrist_0_rgb", 3, 3),
    ]);
    obs.instruction.clear();
    obs.token_ids = vec![2, 9_999, 108, 257_151];
    write(
        &act,
        "auto_png_tokens",
        &pb::ActRequest {
            observation: Some(obs),
            clutch: Some(pb::Clutch {
                mode: pb::ClutchMode::Auto as i32,
                threshold: Some(0.75),
                percentile: None,
                num_candidates: 4,
                num_steps: 5,
                selector: pb::Selector::Medoid as i32,
                symmetric: true,
            }),
            seed: None,
            noise: None,
            sequence: 2,
            keep_context: false,
            rtc: None,
        }
        .encode_to_vec(),
    );
    write(
        &act,
        "always_jpeg",
        &pb::ActRequest {
            observation: Some(observation(vec![encoded(
                "left_wrist_0_rgb",
                jpeg(6, 4),
                0,
                0,
            )])),
            clutch: Some(pb::Clutch {
                mode: pb::ClutchMode::Always as i32,
                percentile: Some(90.0),
                num_candidates: 2,
                selector: pb::Selector::Critic as i32,
                ..Default::default()
            }),
            seed: Some(42),
            noise: None,
            sequence: 3,
            keep_context: false,
            rtc: None,
        }
        .encode_to_vec(),
    );
    write(
        &act,
        "never_noise",
        &pb::ActRequest {
            observation: Some(observation(vec![rgb8("base_0_rgb", 2, 2)])),
            clutch: Some(never),
            seed: None,
            noise: Some(noise(1)),
            sequence: 4,
            keep_context: false,
            rtc: None,
        }
        .encode_to_vec(),
    );
    write(
        &act,
        "defaults",
        &pb::ActRequest {
            observation: Some(observation(vec![rgb8("left_wrist_0_rgb", 1, 1)])),
            ..Default::default()
        }
        .encode_to_vec(),
    );

    // other_requests: the first byte picks the message (0 sample, 1 compare, 2 prefill,
    // 3 release).
    let other = root.join("other_requests");
    let tagged = |tag: u8, m: &dyn Fn() -> Vec<u8>| [vec![tag], m()].concat();
    let ctx = "00112233445566778899aabbccddeeff".to_string();
    write(
        &other,
        "sample_seed",
        &tagged(0, &|| {
            pb::SampleRequest {
                context_id: ctx.clone(),
                num_samples: 2,
                num_steps: 10,
                seed: Some(1),
                noise: None,
                rtc: None,
            }
            .encode_to_vec()
        }),
    );
    write(
        &other,
        "sample_noise",
        &tagged(0, &|| {
            pb::SampleRequest {
                context_id: ctx.clone(),
                num_samples: 1,
                num_steps: 0,
                seed: None,
                noise: Some(noise(1)),
                rtc: None,
            }
            .encode_to_vec()
        }),
    );
    write(
        &other,
        "compare",
        &tagged(1, &|| {
            pb::CompareRequest {
                context_id: ctx.clone(),
                pairs: vec![pb::ChunkPair {
                    a: Some(chunk()),
                    b: Some(chunk()),
                }],
                symmetric: true,
            }
            .encode_to_vec()
        }),
    );
    write(
        &other,
        "prefill",
        &tagged(2, &|| {
            pb::PrefillRequest {
                observation: Some(observation(vec![
                    rgb8("base_0_rgb", 2, 3),
                    encoded("left_wrist_0_rgb", png(3, 2), 0, 0),
                ])),
            }
            .encode_to_vec()
        }),
    );
    write(
        &other,
        "release",
        &tagged(3, &|| {
            pb::ReleaseRequest {
                context_id: ctx.clone(),
            }
            .encode_to_vec()
        }),
    );
}
