//! The LeRobot dataset reader against `tests/fixtures/lerobot/tiny_dataset` and the reference
//! values LeRobot itself produced (`tiny_dataset_expected.json`).

use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};
use vla_attc::dataset::{Dataset, DatasetError, FeatureMap, Pixels};

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/lerobot/tiny_dataset")
}

fn expected() -> serde_json::Value {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/lerobot/tiny_dataset_expected.json");
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

fn f32s(v: &serde_json::Value) -> Vec<f32> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let dst = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &dst);
        } else {
            std::fs::copy(e.path(), dst).unwrap();
        }
    }
}

fn copy_fixture() -> (tempfile::TempDir, PathBuf) {
    let tmp = tempfile::tempdir().unwrap();
    let dst = tmp.path().join("tiny_dataset");
    copy_dir(&fixture(), &dst);
    (tmp, dst)
}

#[test]
fn frame_count_and_metadata() {
    let ds = Dataset::open(fixture()).unwrap();
    let exp = expected();
    assert_eq!(ds.len(), 135);
    assert_eq!(ds.len() as u64, exp["total_frames"].as_u64().unwrap());
    assert_eq!(ds.fps(), exp["fps"].as_f64().unwrap());
    assert_eq!(ds.info().codebase_version, "v3.0");
    assert_eq!(ds.state_dim(), 8);
    assert_eq!(ds.action_dim(), 7);
    assert_eq!(
        ds.image_features(),
        vec![
            "observation.images.base_0_rgb",
            "observation.images.left_wrist_0_rgb"
        ]
    );
    let st = ds.stats("observation.state").unwrap();
    assert_eq!(st["mean"].len(), 8);
    assert_eq!(st["count"], vec![135.0]);
    assert_eq!(ds.tasks().len(), 3);
}

#[test]
fn episodes_match_expected() {
    let ds = Dataset::open(fixture()).unwrap();
    let exp = expected();
    let eps = exp["episodes"].as_array().unwrap();
    assert_eq!(ds.episodes().len(), eps.len());
    for (e, x) in ds.episodes().iter().zip(eps) {
        assert_eq!(e.episode_index, x["episode_index"].as_i64().unwrap());
        assert_eq!(e.length as u64, x["length"].as_u64().unwrap());
        assert_eq!(e.tasks, vec![x["task"].as_str().unwrap().to_string()]);
        assert_eq!(
            e.dataset_from_index as u64,
            x["dataset_from_index"].as_u64().unwrap()
        );
        assert_eq!(
            e.dataset_to_index as u64,
            x["dataset_to_index"].as_u64().unwrap()
        );
        // Every frame of the episode says so, and carries the episode's task.
        for i in e.dataset_from_index..e.dataset_to_index {
            let f = ds.frame_no_images(i).unwrap();
            assert_eq!(f.episode, e.episode_index);
            assert_eq!(f.index_in_episode, i - e.dataset_from_index);
            assert_eq!(f.task, x["task"].as_str().unwrap());
        }
    }
}

#[test]
fn frames_match_expected_bit_for_bit() {
    let ds = Dataset::open(fixture()).unwrap();
    let exp = expected();
    let frames = exp["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 12);
    for x in frames {
        let i = x["index"].as_u64().unwrap() as usize;
        let f = ds.frame(i).unwrap();
        assert_eq!(f.index, i);
        assert_eq!(f.episode, x["episode_index"].as_i64().unwrap());
        assert_eq!(
            f.index_in_episode as u64,
            x["frame_index"].as_u64().unwrap()
        );
        assert_eq!(f.timestamp as f32, x["timestamp"].as_f64().unwrap() as f32);
        assert_eq!(f.state, f32s(&x["observation.state"]), "state of frame {i}");
        assert_eq!(f.action, f32s(&x["action"]), "action of frame {i}");
        assert_eq!(f.images.len(), 2);
        for (key, px) in &f.images {
            let Pixels::Rgb8 {
                height,
                width,
                data,
            } = px
            else {
                panic!("frame {i} {key}: not decoded");
            };
            assert_eq!((*height, *width), (224, 224));
            let sha = format!("{:x}", Sha256::digest(data));
            assert_eq!(
                sha,
                x[format!("sha256:{key}")].as_str().unwrap(),
                "frame {i} {key}"
            );
            let at = (112 * 224 + 112) * 3;
            let want: Vec<u8> = x[format!("pixel[112,112]:{key}")]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_u64().unwrap() as u8)
                .collect();
            assert_eq!(&data[at..at + 3], &want[..], "pixel of frame {i} {key}");
        }
    }
}

#[test]
fn decoded_image_equals_the_stored_png_decoded_independently() {
    let ds = Dataset::open(fixture()).unwrap();
    let key = "observation.images.left_wrist_0_rgb";
    let Pixels::Encoded(png) = ds.image(52, key, false).unwrap() else {
        panic!("expected the stored bytes");
    };
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    let independent = image::load_from_memory_with_format(&png, image::ImageFormat::Png)
        .unwrap()
        .to_rgb8();
    let Pixels::Rgb8 {
        height,
        width,
        data,
    } = ds.image(52, key, true).unwrap()
    else {
        panic!("expected decoded pixels");
    };
    assert_eq!((height, width), independent.dimensions());
    assert_eq!(data, independent.into_raw());
    // frame_encoded hands out the same bytes.
    let f = ds.frame_encoded(52).unwrap();
    let (_, Pixels::Encoded(same)) = &f.images[1] else {
        panic!("expected encoded");
    };
    assert_eq!(same, &png);
}

#[test]
fn action_chunk_pads_at_episode_end() {
    let ds = Dataset::open(fixture()).unwrap();
    let d = ds.action_dim();
    // Last frame of episode 0 (index 29): 1 real step + 4 pads repeating it.
    let (a, pad) = ds.action_chunk(29, 5).unwrap();
    assert_eq!(a.len(), 5 * d);
    assert_eq!(pad, vec![false, true, true, true, true]);
    let last = ds.frame_no_images(29).unwrap().action;
    for t in 0..5 {
        assert_eq!(&a[t * d..(t + 1) * d], &last[..], "step {t}");
    }
    // Never reads into episode 1.
    let first_of_next = ds.frame_no_images(30).unwrap().action;
    assert_ne!(first_of_next, last);
    // Inside an episode: consecutive real actions.
    let (a, pad) = ds.action_chunk(27, 5).unwrap();
    assert_eq!(pad, vec![false, false, false, true, true]);
    for t in 0..3 {
        assert_eq!(
            &a[t * d..(t + 1) * d],
            &ds.frame_no_images(27 + t).unwrap().action[..]
        );
    }
    assert_eq!(&a[4 * d..], &last[..]);
    // A full chunk at the start of an episode: no padding.
    let (a, pad) = ds.action_chunk(75, 50).unwrap();
    assert_eq!(a.len(), 50 * d);
    assert!(pad.iter().all(|p| !p));
    assert!(matches!(
        ds.action_chunk(135, 5),
        Err(DatasetError::FrameOutOfRange {
            index: 135,
            len: 135
        })
    ));
}

#[test]
fn feature_map_resolves_cameras_and_names_missing_ones() {
    let ds = Dataset::open(fixture()).unwrap();
    let m = FeatureMap::default();
    let r = m
        .resolve_cameras(&["base_0_rgb", "left_wrist_0_rgb"], &ds.image_features())
        .unwrap();
    assert_eq!(
        r[0],
        ("observation.images.base_0_rgb".into(), "base_0_rgb".into())
    );
    let e = m
        .resolve_cameras(&["right_wrist_0_rgb"], &ds.image_features())
        .unwrap_err();
    assert!(matches!(e, DatasetError::MissingCamera { .. }));
    assert!(e.to_string().contains("right_wrist_0_rgb"), "{e}");
    let m = FeatureMap::parse(&["observation.images.base_0_rgb=right_wrist_0_rgb"]).unwrap();
    let r = m
        .resolve_cameras(&["right_wrist_0_rgb"], &ds.image_features())
        .unwrap();
    assert_eq!(r[0].0, "observation.images.base_0_rgb");
}

#[test]
fn missing_feature_is_named() {
    let m = FeatureMap::parse(&["observation.joints=state"]).unwrap();
    let e = Dataset::open_with(fixture(), m).err().unwrap();
    match &e {
        DatasetError::MissingFeature { feature, available } => {
            assert_eq!(feature, "observation.joints");
            assert!(available.contains("observation.state"));
        }
        other => panic!("unexpected {other}"),
    }
    let ds = Dataset::open(fixture()).unwrap();
    let e = ds.image(0, "observation.images.top", true).unwrap_err();
    assert!(e.to_string().contains("observation.images.top"), "{e}");
}

#[test]
fn truncated_parquet_is_an_error_naming_the_file() {
    let (_tmp, dir) = copy_fixture();
    let file = dir.join("data/chunk-000/file-000.parquet");
    let len = std::fs::metadata(&file).unwrap().len();
    let f = std::fs::OpenOptions::new().write(true).open(&file).unwrap();
    f.set_len(len / 2).unwrap();
    drop(f);
    let e = Dataset::open(&dir).err().unwrap();
    assert!(matches!(e, DatasetError::Parquet { .. }), "{e}");
    assert!(e.to_string().contains("file-000.parquet"), "{e}");
}

#[test]
fn garbage_data_file_and_missing_meta_file_are_errors() {
    // Garbage in place of the whole data file: an error, never a panic.
    let (_tmp, dir) = copy_fixture();
    std::fs::write(
        dir.join("data/chunk-000/file-000.parquet"),
        b"PAR1 not really PAR1",
    )
    .unwrap();
    assert!(Dataset::open(&dir).is_err());
    // Missing meta files name the file.
    let (_tmp2, dir2) = copy_fixture();
    std::fs::remove_file(dir2.join("meta/tasks.parquet")).unwrap();
    let e = Dataset::open(&dir2).err().unwrap();
    assert!(e.to_string().contains("tasks.parquet"), "{e}");
}

#[test]
fn unsupported_codebase_version_is_refused() {
    for v in ["v2.1", "v2.0", "v1.6", "v4.0"] {
        let (_tmp, dir) = copy_fixture();
        let p = dir.join("meta/info.json");
        let text = std::fs::read_to_string(&p)
            .unwrap()
            .replace("\"v3.0\"", &format!("\"{v}\""));
        std::fs::write(&p, text).unwrap();
        let e = Dataset::open(&dir).err().unwrap();
        match &e {
            DatasetError::UnsupportedVersion { version, path } => {
                assert_eq!(version, v);
                assert!(path.ends_with("meta/info.json"));
            }
            other => panic!("unexpected {other}"),
        }
        assert!(e.to_string().contains("v3.0"), "{e}");
    }
}

#[test]
fn video_feature_without_ffmpeg_names_the_feature() {
    // Turn one camera into a video feature; with an empty PATH the error names it.
    let (_tmp, dir) = copy_fixture();
    let p = dir.join("meta/info.json");
    let mut info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    info["features"]["observation.images.base_0_rgb"]["dtype"] = "video".into();
    info["video_path"] =
        "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4".into();
    std::fs::write(&p, serde_json::to_string(&info).unwrap()).unwrap();
    let mut ds = Dataset::open(&dir).unwrap();
    let empty = tempfile::tempdir().unwrap();
    ds.set_ffmpeg_search_path(empty.path().as_os_str());
    let e = ds.frame(0).unwrap_err();
    assert!(matches!(e, DatasetError::FfmpegMissing { .. }), "{e}");
    assert!(
        e.to_string().contains("observation.images.base_0_rgb"),
        "{e}"
    );
    assert!(e.to_string().contains("ffmpeg"), "{e}");
    // The other camera is still an image and still reads.
    assert!(ds
        .image(0, "observation.images.left_wrist_0_rgb", true)
        .is_ok());
}

#[test]
fn inconsistent_episode_ranges_are_refused() {
    use arrow_array::{Array, Int64Array, RecordBatch};
    let (_tmp, dir) = copy_fixture();
    let p = dir.join("meta/episodes/chunk-000/file-000.parquet");
    let f = std::fs::File::open(&p).unwrap();
    let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(f)
        .unwrap()
        .build()
        .unwrap();
    let batches: Vec<RecordBatch> = reader.map(|b| b.unwrap()).collect();
    let schema = batches[0].schema();
    let idx = schema.index_of("dataset_to_index").unwrap();
    let mut out = Vec::new();
    for b in &batches {
        let mut cols = b.columns().to_vec();
        let col = cols[idx].as_any().downcast_ref::<Int64Array>().unwrap();
        // Every range one frame longer than the episode's length.
        let v: Vec<i64> = col.values().iter().map(|x| x + 1).collect();
        cols[idx] = std::sync::Arc::new(Int64Array::from(v));
        out.push(RecordBatch::try_new(schema.clone(), cols).unwrap());
    }
    let mut w =
        parquet::arrow::ArrowWriter::try_new(std::fs::File::create(&p).unwrap(), schema, None)
            .unwrap();
    for b in &out {
        w.write(b).unwrap();
    }
    w.close().unwrap();
    let e = Dataset::open(&dir).err().unwrap();
    assert!(matches!(e, DatasetError::Invalid { .. }), "{e}");
    assert!(e.to_string().contains("episode 0"), "{e}");
    assert!(
        e.to_string().contains("file-000.parquet") || e.to_string().contains("meta/episodes"),
        "{e}"
    );
}
