//! Golden parity with LeRobot 0.6.1 on the tiny PI0 / PI0.5 / SmolVLA fixtures (made by the
//! real library): preprocessing, prefix embeddings, the velocity at t=1, the full sampler,
//! the unnormalized actions and the shared-prefix N-sample case.

mod common;

use candle_core::{Device, Tensor};
use common::{fixture_dir, max_abs_diff, Golden};
use vla_attc::model::{LoadOptions, Placement, Policy, Precision};

const TOL: f32 = 1e-4;

/// `emb_tol`: the prefix embeddings' budget (SmolVLA's are scaled by sqrt(width), up to ~30).
fn check(kind: &str, emb_tol: f32) {
    let policy = Policy::load(&fixture_dir(kind), &LoadOptions::default()).unwrap();
    let g = Golden::load(kind);
    let info = policy.info().clone();
    let (h, pd) = (info.horizon, info.max_action_dim);
    for b in 0..g.get("in.noise").dim(0).unwrap() {
        let obs = policy.preprocess(&g.observation(b)).unwrap();
        let e = max_abs_diff(&obs.state_norm, &g.row_f32("pre.state_norm", b));
        assert!(e < 1e-6, "{kind} row {b}: state_norm off by {e}");

        let mask = g.row_i64("pre.lang_mask", b);
        let want: Vec<u32> = g
            .row_i64("pre.lang_tokens", b)
            .iter()
            .zip(&mask)
            .filter(|(_, m)| **m == 1)
            .map(|(t, _)| *t as u32)
            .collect();
        assert_eq!(obs.tokens, want, "{kind} row {b}: tokens");

        let emb = policy
            .embed_prefix(&obs)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let pad = g.row_i64("mid.prefix_pad_masks", b);
        let gold = g.row_f32("mid.prefix_embs", b);
        let w = gold.len() / pad.len();
        let valid: Vec<f32> = pad
            .iter()
            .enumerate()
            .filter(|(_, m)| **m == 1)
            .flat_map(|(i, _)| gold[i * w..(i + 1) * w].to_vec())
            .collect();
        let e = max_abs_diff(&emb, &valid);
        assert!(e < emb_tol, "{kind} row {b}: prefix embeddings off by {e}");

        let ctx = policy.prefill(&obs).unwrap();
        let noise = g.row_f32("in.noise", b);
        let x = Tensor::from_slice(&noise, (1, h, pd), &Device::Cpu).unwrap();
        let v = policy
            .velocity(&ctx, &x, 1.0)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let e = max_abs_diff(&v, &g.row_f32("mid.v_t_at_t1", b));
        assert!(e < TOL, "{kind} row {b}: v(t=1) off by {e}");

        let padded = policy.sample(&ctx, &noise, 1, info.default_steps).unwrap();
        let e = max_abs_diff(&padded, &g.row_f32("out.actions_padded_norm", b));
        assert!(e < TOL, "{kind} row {b}: padded actions off by {e}");
        let sliced = policy.slice_actions(&padded, 1);
        let e = max_abs_diff(&sliced, &g.row_f32("out.actions_norm", b));
        assert!(e < TOL, "{kind} row {b}: normalized actions off by {e}");
        let real = policy.unnormalize_actions(&sliced);
        let e = max_abs_diff(&real, &g.row_f32("out.actions", b));
        assert!(e < TOL, "{kind} row {b}: actions off by {e}");
        eprintln!("{kind} row {b}: actions max abs err {e:.2e}");
    }

    // Shared prefill: row 0's observation, 4 noises, one prefill, one batched sample call.
    let obs = policy.preprocess(&g.observation(0)).unwrap();
    let ctx = policy.prefill(&obs).unwrap();
    let noise = g
        .get("ttc.noise")
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let out = policy.sample(&ctx, &noise, 4, info.default_steps).unwrap();
    let want = g
        .get("ttc.actions_norm")
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let e = max_abs_diff(&policy.slice_actions(&out, 4), &want);
    assert!(e < TOL, "{kind}: shared-prefill ttc actions off by {e}");
}

#[test]
fn pi0_matches_lerobot() {
    check("tiny_pi0", 1e-5);
}

#[test]
fn pi05_matches_lerobot() {
    check("tiny_pi05", 1e-5);
}

#[test]
fn smolvla_matches_lerobot() {
    check("tiny_smolvla", 1e-4);
}

// Other SmolVLA settings, each made by lerobot 0.6.1 with shared/tools/make_tiny_smolvla.py
// (tests/fixtures/lerobot/REGENERATE.md): self-attention in every layer with the image
// special tokens, three cameras of which one is absent and one `empty_cameras` place (its
// special tokens stay in the prefix), state 8 / actions 7; and 2 expert layers under 4 VLM
// layers (VLM layers 1 and 3 pass the suffix through, layer 2 is cross), 5 steps, a prompt
// past the 48-token limit (truncated) and `pad_language_to: longest`.
#[test]
fn smolvla_self_attention_special_tokens_and_an_empty_camera_match_lerobot() {
    check("tiny_smolvla_selfattn", 1e-4);
}

#[test]
fn smolvla_with_fewer_expert_layers_and_a_truncated_prompt_matches_lerobot() {
    check("tiny_smolvla_fewer_experts", 1e-4);
}

// A checkpoint stored as real SmolVLA checkpoints are (`load_vlm_weights: true`: the VLM and
// the expert in bf16): in f32 compute we match lerobot's own f32 compute of the same weights
// within 1e-4; lerobot's default path runs it in mixed bf16, which our bf16 placement matches
// within the bf16 budget (docs/MODEL.md, SmolVLA precision).
#[test]
fn smolvla_bf16_stored_weights_match_lerobot_f32_and_bf16_compute() {
    let kind = "tiny_smolvla_bf16";
    let g = Golden::load(kind);
    for (placement, key, max, mean) in [
        (
            Placement::default(),
            "alt.actions_norm_f32_compute",
            TOL,
            TOL,
        ),
        (
            Placement {
                device: Device::Cpu,
                precision: Precision::Bf16,
            },
            "out.actions_norm",
            5e-2,
            1e-2,
        ),
    ] {
        let policy = Policy::load(
            &fixture_dir(kind),
            &LoadOptions {
                placement,
                ..Default::default()
            },
        )
        .unwrap();
        for b in 0..2 {
            let obs = policy.preprocess(&g.observation(b)).unwrap();
            let ctx = policy.prefill(&obs).unwrap();
            let noise = g.row_f32("in.noise", b);
            let out = policy
                .sample(&ctx, &noise, 1, policy.info().default_steps)
                .unwrap();
            let got = policy.slice_actions(&out, 1);
            let want = g.row_f32(key, b);
            let e = max_abs_diff(&got, &want);
            let m = got
                .iter()
                .zip(&want)
                .map(|(a, b)| (a - b).abs())
                .sum::<f32>()
                / want.len() as f32;
            eprintln!(
                "{kind} {:?} row {b} vs {key}: max {e:.2e} mean {m:.2e}",
                policy.placement().precision
            );
            assert!(
                e < max && m < mean,
                "{kind} row {b} vs {key}: max {e}, mean {m}"
            );
        }
    }
}

// A camera declared in config.json but absent from the observation: LeRobot feeds an all -1
// image whose tokens are masked; we skip computing it. The goldens were made by LeRobot with
// the masked camera, so matching them shows the result does not depend on whether a fully
// masked camera's tokens are computed.
#[test]
fn pi0_with_a_missing_camera_matches_lerobot() {
    check("tiny_pi0_missing_cam", 1e-5);
}

#[test]
fn pi05_with_a_missing_camera_matches_lerobot() {
    check("tiny_pi05_missing_cam", 1e-5);
}

// `parity` (the command gpu-check.sh runs on a GPU) on the CPU in f32: every row and the
// shared-prefix case inside 1e-4 of LeRobot, and a wrong golden fails the report.
#[test]
fn the_parity_report_holds_f32_to_1e_4() {
    for kind in ["tiny_pi0", "tiny_pi05", "tiny_smolvla"] {
        let r = vla_attc::jobs::parity::run(&fixture_dir(kind), Placement::default()).unwrap();
        eprintln!("{}", r.table());
        assert!(r.passed, "{kind}: {}", r.table());
        assert_eq!(r.cases.len(), 3, "2 rows + the shared-prefix case");
        assert!(r.cases.iter().all(|c| c.max_abs < 1e-4 && c.values > 0));
    }
}

// bf16 under LeRobot's mixed rule (the VLM and expert matrices in bf16), run on the CPU
// here because no GPU is: the same code path `--device cuda --dtype bf16` takes, held to
// the bf16 budget (5e-2 max, 1e-2 mean) against LeRobot's f32 goldens. It must also differ
// from f32 (else the dtype was never applied).
#[test]
fn bf16_stays_inside_the_bf16_budget() {
    for kind in ["tiny_pi0", "tiny_pi05", "tiny_smolvla"] {
        let placement = Placement {
            device: Device::Cpu,
            precision: Precision::Bf16,
        };
        let r = vla_attc::jobs::parity::run(&fixture_dir(kind), placement).unwrap();
        eprintln!("{}", r.table());
        assert!(r.passed, "{kind}: {}", r.table());
        assert!(
            r.cases.iter().any(|c| c.max_abs > 1e-4),
            "{kind}: bf16 gave f32's numbers: {}",
            r.table()
        );
    }
}
