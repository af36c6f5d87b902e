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
