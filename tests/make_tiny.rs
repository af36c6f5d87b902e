//! `make-tiny` writes checkpoints in the LeRobot layout that the loader reads back.

use vla_attc::model::make_tiny::{write_checkpoint, MakeTinyOptions, Preset};
use vla_attc::model::{LoadOptions, Pixels, Policy, PolicyKind, RawImage, RawObservation};

fn obs() -> RawObservation {
    RawObservation {
        images: vec![RawImage {
            camera: "base_0_rgb".into(),
            pixels: Pixels::Rgb8 {
                height: 60,
                width: 80,
                data: (0..60 * 80 * 3).map(|i| (i % 251) as u8).collect(),
            },
        }],
        state: vec![0.1; 8],
        instruction: "pick up the red cube".into(),
        token_ids: vec![],
    }
}

#[test]
fn tiny_checkpoints_round_trip_through_the_loader() {
    for kind in [PolicyKind::Pi0, PolicyKind::Pi05] {
        let dir = tempfile::tempdir().unwrap();
        let opts = MakeTinyOptions {
            kind,
            preset: Preset::Tiny,
            seed: 3,
            out: dir.path().to_path_buf(),
        };
        write_checkpoint(&opts).unwrap();
        for f in [
            "config.json",
            "model.safetensors",
            "policy_preprocessor.json",
            "policy_postprocessor.json",
            "policy_postprocessor_step_0_unnormalizer_processor.safetensors",
            "tokenizer.json",
            "vla_attc.json",
        ] {
            assert!(dir.path().join(f).exists(), "{f} missing");
        }
        let p = Policy::load(dir.path(), &LoadOptions::default()).unwrap();
        assert_eq!(p.info().kind, kind);
        assert_eq!(p.info().cameras, vec!["base_0_rgb", "left_wrist_0_rgb"]);
        assert_eq!((p.info().state_dim, p.info().action_dim), (8, 7));
        let prep = p.preprocess(&obs()).unwrap();
        let ctx = p.prefill(&prep).unwrap();
        assert_eq!(ctx.prefix_tokens(), 256 + prep.tokens.len());
        let n = 2;
        let noise = vec![0.5f32; n * 50 * 32];
        let a = p.sample(&ctx, &noise, n, 3).unwrap();
        assert_eq!(a.len(), n * 50 * 32);
        assert!(a.iter().all(|v| v.is_finite()));

        // Same seed, same bytes.
        let dir2 = tempfile::tempdir().unwrap();
        write_checkpoint(&MakeTinyOptions {
            out: dir2.path().to_path_buf(),
            ..opts
        })
        .unwrap();
        let a = std::fs::read(dir.path().join("model.safetensors")).unwrap();
        let b = std::fs::read(dir2.path().join("model.safetensors")).unwrap();
        assert!(a == b, "make-tiny is not deterministic for a seed");
    }
}

fn smolvla_obs(cameras: &[&str]) -> RawObservation {
    RawObservation {
        images: cameras
            .iter()
            .map(|c| RawImage {
                camera: c.to_string(),
                pixels: Pixels::Rgb8 {
                    height: 60,
                    width: 80,
                    data: (0..60 * 80 * 3).map(|i| (i % 241) as u8).collect(),
                },
            })
            .collect(),
        state: vec![0.1; 6],
        instruction: "pick up the red cube".into(),
        token_ids: vec![],
    }
}

/// SmolVLA's tiny and bench presets load, and the prefix is the cameras' image tokens
/// (64 or 256 patches shuffled by 4: 4 or 16 each), the prompt and the state token.
#[test]
fn smolvla_checkpoints_round_trip_through_the_loader() {
    for (preset, per_camera, image_size, seed) in
        [(Preset::Tiny, 4, 128, 3), (Preset::Bench, 16, 256, 4)]
    {
        let dir = tempfile::tempdir().unwrap();
        let opts = MakeTinyOptions {
            kind: PolicyKind::SmolVla,
            preset,
            seed,
            out: dir.path().to_path_buf(),
        };
        write_checkpoint(&opts).unwrap();
        for f in [
            "config.json",
            "model.safetensors",
            "policy_preprocessor.json",
            "policy_preprocessor_step_5_normalizer_processor.safetensors",
            "policy_postprocessor.json",
            "policy_postprocessor_step_0_unnormalizer_processor.safetensors",
            "tokenizer.json",
            "vla_attc.json",
        ] {
            assert!(dir.path().join(f).exists(), "{preset:?}: {f} missing");
        }
        let p = Policy::load(dir.path(), &LoadOptions::default()).unwrap();
        let info = p.info();
        assert_eq!(info.kind, PolicyKind::SmolVla);
        assert_eq!(info.cameras, vec!["camera1", "camera2", "camera3"]);
        assert_eq!((info.state_dim, info.action_dim), (6, 6));
        assert_eq!((info.horizon, info.max_action_dim), (50, 32));
        assert_eq!((info.image_size, info.default_steps), (image_size, 10));
        assert_eq!(info.tokenizer_max_length, 48);
        assert!(info.vocab_size >= 512);

        // All cameras, then one missing (dropped: empty_cameras is 0).
        for cams in [
            &["camera1", "camera2", "camera3"][..],
            &["camera1", "camera3"],
        ] {
            let prep = p.preprocess(&smolvla_obs(cams)).unwrap();
            // "pick up the red cube\n": pick, Ġup, Ġthe, Ġred, Ġcube, Ċ.
            assert_eq!(prep.tokens.len(), 6, "{:?}", prep.tokens);
            assert!(prep.tokens.iter().all(|&t| (t as usize) < info.vocab_size));
            let ctx = p.prefill(&prep).unwrap();
            assert_eq!(
                ctx.prefix_tokens(),
                cams.len() * per_camera + prep.tokens.len() + 1,
                "{preset:?} {cams:?}"
            );
            let n = if preset == Preset::Tiny { 2 } else { 1 };
            let noise = vec![0.5f32; n * 50 * 32];
            let a = p.sample(&ctx, &noise, n, 3).unwrap();
            assert_eq!(a.len(), n * 50 * 32);
            assert!(a.iter().all(|v| v.is_finite()), "{preset:?}: not finite");
            assert!(a.iter().any(|&v| v != a[0]), "{preset:?}: constant actions");
        }

        if preset == Preset::Tiny {
            let dir2 = tempfile::tempdir().unwrap();
            write_checkpoint(&MakeTinyOptions {
                out: dir2.path().to_path_buf(),
                ..opts
            })
            .unwrap();
            for f in ["model.safetensors", "tokenizer.json", "config.json"] {
                let a = std::fs::read(dir.path().join(f)).unwrap();
                let b = std::fs::read(dir2.path().join(f)).unwrap();
                assert!(
                    a == b,
                    "make-tiny smolvla is not deterministic for a seed: {f}"
                );
            }
        }
    }
}
