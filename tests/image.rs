//! Image preprocessing (`vla_attc::model::image`) against real torch, plus decode errors.
//!
//! The fixture `tests/fixtures/resize/resize_cases.safetensors` was written by
//! `tests/fixtures/resize/make_resize_fixture.py` with torch's `F.interpolate(bilinear,
//! align_corners=False)` + clamp + centred `F.pad` (see that script for versions).

use std::path::PathBuf;

use safetensors::{Dtype, SafeTensors};
use vla_attc::model::image::{decode, resize_with_pad, to_chw_signed, Rgb8Image};
use vla_attc::model::{ModelError, Pixels};

const TOLERANCE: f32 = 1e-6;

fn fixture_path() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/resize/resize_cases.safetensors")
}

fn f32_values(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

fn rgb8(height: usize, width: usize, data: Vec<u8>) -> Pixels {
    Pixels::Rgb8 {
        height: height as u32,
        width: width as u32,
        data,
    }
}

/// A deterministic RGB8 test pattern.
fn pattern(height: usize, width: usize) -> Vec<u8> {
    let mut v = Vec::with_capacity(height * width * 3);
    for y in 0..height {
        for x in 0..width {
            v.push((x * 255 / width.max(2).saturating_sub(1).max(1)) as u8);
            v.push((y * 37 % 256) as u8);
            v.push(((x * 13 + y * 7) % 256) as u8);
        }
    }
    v
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max)
}

#[test]
fn resize_with_pad_matches_torch() {
    let bytes = std::fs::read(fixture_path()).expect("read fixture");
    let st = SafeTensors::deserialize(&bytes).expect("parse fixture");
    let mut names: Vec<String> = st
        .names()
        .into_iter()
        .filter_map(|n| n.strip_suffix(".input").map(str::to_owned))
        .collect();
    names.sort();
    assert!(names.len() >= 2, "fixture has cases {names:?}");

    let mut worst = 0.0f32;
    for name in &names {
        let input = st.tensor(&format!("{name}.input")).unwrap();
        let output = st.tensor(&format!("{name}.output")).unwrap();
        assert_eq!(input.dtype(), Dtype::U8);
        assert_eq!(output.dtype(), Dtype::F32);
        let (h, w) = (input.shape()[0], input.shape()[1]);
        assert_eq!(input.shape(), &[h, w, 3]);
        assert_eq!(output.shape(), &[224, 224, 3]);

        let field = format!("observation.images[{name}].rgb8");
        let img_pixels = rgb8(h, w, input.data().to_vec());
        let img = decode(&img_pixels, &field).unwrap();
        let ours = resize_with_pad(&img, 224, 224);
        assert_eq!((ours.height, ours.width), (224, 224));
        let theirs = f32_values(output.data());
        let err = max_abs_diff(&ours.data, &theirs);
        println!("{name} ({h}x{w}): max abs error vs torch = {err:e}");
        assert!(
            err <= TOLERANCE,
            "{name}: max abs error {err} > {TOLERANCE}"
        );
        worst = worst.max(err);
    }
    println!(
        "worst max abs error vs torch over {} cases = {worst:e}",
        names.len()
    );
}

#[test]
fn same_size_is_returned_unchanged() {
    let img_pixels = rgb8(224, 224, pattern(224, 224));
    let img = decode(&img_pixels, "f").unwrap();
    let out = resize_with_pad(&img, 224, 224);
    assert_eq!(out, img.to_f32());
}

#[test]
fn one_side_matching_still_pads() {
    // 224x100: no interpolation along either axis, but padded to 224x224 (62 columns left).
    let img_pixels = rgb8(224, 100, pattern(224, 100));
    let img = decode(&img_pixels, "f").unwrap();
    let out = resize_with_pad(&img, 224, 224);
    for y in 0..224 {
        for x in 0..224 {
            for c in 0..3 {
                let got = out.data[(y * 224 + x) * 3 + c];
                let want = if (62..162).contains(&x) {
                    img.data[(y * 100 + x - 62) * 3 + c] as f32 / 255.0
                } else {
                    0.0
                };
                assert_eq!(got, want, "at ({y}, {x}, {c})");
            }
        }
    }
}

#[test]
fn png_decodes_to_the_same_pixels_as_rgb8() {
    let (h, w) = (19, 31);
    let raw = pattern(h, w);
    let buf = image::RgbImage::from_raw(w as u32, h as u32, raw.clone()).unwrap();
    let mut png = Vec::new();
    buf.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    let from_png_pixels = Pixels::Encoded(png);
    let from_png = decode(&from_png_pixels, "observation.images[0].encoded").unwrap();
    let from_raw_pixels = rgb8(h, w, raw);
    let from_raw = decode(&from_raw_pixels, "observation.images[0].rgb8").unwrap();
    assert_eq!((from_png.height, from_png.width), (h, w));
    assert_eq!(from_png, from_raw);
    // Raw pixels are used as sent; they become k / 255 exactly.
    assert_eq!(from_raw.data[3], pattern(h, w)[3]);
    assert_eq!(from_raw.to_f32().data[3], pattern(h, w)[3] as f32 / 255.0);
}

#[test]
fn jpeg_decodes() {
    let (h, w) = (16, 24);
    let buf = image::RgbImage::from_raw(w as u32, h as u32, vec![200u8; h * w * 3]).unwrap();
    let mut jpg = Vec::new();
    buf.write_to(
        &mut std::io::Cursor::new(&mut jpg),
        image::ImageFormat::Jpeg,
    )
    .unwrap();
    let img_pixels = Pixels::Encoded(jpg);
    let img = decode(&img_pixels, "f").unwrap();
    assert_eq!((img.height, img.width, img.data.len()), (h, w, h * w * 3));
    // A flat image survives JPEG almost exactly.
    assert!(img.data.iter().all(|&v| (i32::from(v) - 200).abs() < 3));
}

fn expect_invalid(result: vla_attc::model::Result<Rgb8Image<'_>>, field: &str, rule_has: &str) {
    match result {
        Err(ModelError::InvalidInput { field: f, rule }) => {
            assert_eq!(f, field);
            assert!(rule.contains(rule_has), "rule {rule:?} lacks {rule_has:?}");
        }
        other => panic!("expected InvalidInput, got {other:?}"),
    }
}

#[test]
fn truncated_rgb8_is_invalid_input() {
    let field = "observation.images[0].rgb8";
    expect_invalid(
        decode(&rgb8(224, 224, vec![0u8; 10]), field),
        field,
        "expected 150528 bytes (224x224x3), got 10",
    );
    expect_invalid(decode(&rgb8(0, 5, vec![]), field), field, "must be >= 1");
    // Sizes whose product overflows must not panic either.
    expect_invalid(
        decode(
            &rgb8(u32::MAX as usize, u32::MAX as usize, vec![1, 2, 3]),
            field,
        ),
        field,
        "got 3",
    );
}

#[test]
fn garbage_bytes_are_invalid_input() {
    let field = "observation.images[1].encoded";
    for bytes in [
        b"definitely not an image".to_vec(),
        Vec::new(),
        // A PNG signature followed by junk.
        [
            &[0x89, b'P', b'N', b'G', 0x0d, 0x0a, 0x1a, 0x0a][..],
            &[7u8; 40][..],
        ]
        .concat(),
        // A JPEG SOI marker followed by junk.
        [&[0xff, 0xd8, 0xff][..], &[0u8; 40][..]].concat(),
    ] {
        expect_invalid(
            decode(&Pixels::Encoded(bytes), field),
            field,
            "cannot decode as PNG or JPEG",
        );
    }
}

#[test]
fn one_by_one_image_works() {
    let img_pixels = rgb8(1, 1, vec![255, 0, 51]);
    let img = decode(&img_pixels, "f").unwrap();
    assert_eq!(img.data.as_ref(), &[255, 0, 51]);
    let out = resize_with_pad(&img, 224, 224);
    assert_eq!((out.height, out.width), (224, 224));
    // ratio = 1/224 on both sides: the whole output is the one pixel, no padding. Torch
    // (2 threads) gives exactly k / 255 at every output pixel here too.
    for px in out.data.chunks_exact(3) {
        assert_eq!(px, &[1.0, 0.0, 51.0 / 255.0]);
    }
    let chw = to_chw_signed(&out);
    assert_eq!(chw.len(), 3 * 224 * 224);
    assert_eq!(chw[0], 1.0);
    assert_eq!(chw[224 * 224], -1.0);
    assert!((chw[2 * 224 * 224] - (2.0 * 51.0 / 255.0 - 1.0)).abs() < 1e-7);
}

#[test]
fn large_input_resizes() {
    // 4096x2048 -> 224x112 centred in 224x224; checks the fast path does not blow up.
    let (h, w) = (4096usize, 2048usize);
    let mut data = vec![0u8; h * w * 3];
    for (i, v) in data.iter_mut().enumerate() {
        *v = (i % 251) as u8;
    }
    let img_pixels = rgb8(h, w, data);
    let img = decode(&img_pixels, "f").unwrap();
    let start = std::time::Instant::now();
    let out = resize_with_pad(&img, 224, 224);
    println!("4096x2048 resize_with_pad took {:?}", start.elapsed());
    assert_eq!((out.height, out.width), (224, 224));
    let at = |y: usize, x: usize| &out.data[(y * 224 + x) * 3..(y * 224 + x) * 3 + 3];
    assert_eq!(at(100, 0), &[0.0, 0.0, 0.0]);
    assert_eq!(at(100, 55), &[0.0, 0.0, 0.0]);
    assert_eq!(at(100, 168), &[0.0, 0.0, 0.0]);
    assert!(out.data.iter().all(|v| (0.0..=1.0).contains(v)));
    assert!(at(100, 56).iter().chain(at(100, 167)).any(|&v| v > 0.0));
}
