//! The Relative Action Critic on the tiny PI0 fixture with a random critic.

mod common;

use common::{fixture_dir, Golden};
use vla_attc::model::critic::{symmetric_p, Critic};
use vla_attc::model::{LoadOptions, Policy};

struct Setup {
    policy: Policy,
    critic: Critic,
    _dir: tempfile::TempDir,
}

fn setup() -> Setup {
    let policy = Policy::load(&fixture_dir("tiny_pi0"), &LoadOptions::default()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    Critic::write_random(&policy, 32, 7, dir.path()).unwrap();
    let critic = Critic::load(dir.path(), &policy).unwrap();
    Setup {
        policy,
        critic,
        _dir: dir,
    }
}

/// `n` normalized candidate chunks `[n, 50, 7]` drawn from a prefilled context.
fn candidates(s: &Setup, n: usize) -> (vla_attc::model::PrefixContext, Vec<f32>) {
    let g = Golden::load("tiny_pi0");
    let obs = s.policy.preprocess(&g.observation(0)).unwrap();
    let ctx = s.policy.prefill_with(&obs, true).unwrap();
    let noise: Vec<f32> = (0..n * 50 * 32)
        .map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0)
        .collect();
    let out = s.policy.sample(&ctx, &noise, n, 3).unwrap();
    (ctx, s.policy.slice_actions(&out, n))
}

#[test]
fn batched_pairs_equal_one_pair_at_a_time() {
    let s = setup();
    let (ctx, c) = candidates(&s, 6);
    let cctx = s.critic.context(&s.policy, &ctx).unwrap();
    let len = 50 * 7;
    let a = &c[..3 * len];
    let b = &c[3 * len..];
    for symmetric in [false, true] {
        let batched = s.critic.compare(&cctx, a, b, 3, symmetric).unwrap();
        for k in 0..3 {
            let one = s
                .critic
                .compare(
                    &cctx,
                    &a[k * len..(k + 1) * len],
                    &b[k * len..(k + 1) * len],
                    1,
                    symmetric,
                )
                .unwrap();
            assert!(
                (one[0] - batched[k]).abs() < 1e-6,
                "pair {k}: {} vs {}",
                one[0],
                batched[k]
            );
        }
    }
    assert_eq!(
        s.critic.context_builds(),
        1,
        "one context, one projection of its features"
    );
}

#[test]
fn symmetric_mode_sums_to_one_exactly() {
    let s = setup();
    let (ctx, c) = candidates(&s, 8);
    let cctx = s.critic.context(&s.policy, &ctx).unwrap();
    let len = 50 * 7;
    let (a, b) = (&c[..4 * len], &c[4 * len..]);
    let ab = s.critic.compare(&cctx, a, b, 4, true).unwrap();
    let ba = s.critic.compare(&cctx, b, a, 4, true).unwrap();
    for k in 0..4 {
        assert_eq!(ab[k] + ba[k], 1.0, "pair {k}: {} + {}", ab[k], ba[k]);
    }
    for (x, y) in [
        (0.0f32, 0.0f32),
        (3.5, -2.25),
        (-80.0, 90.0),
        (1e-7, -1e-7),
        (12.0, 11.999),
    ] {
        assert_eq!(symmetric_p(x, y) + symmetric_p(y, x), 1.0);
    }
    // The plain mode is a real comparison: it is not symmetric by construction.
    let plain_ab = s.critic.compare(&cctx, a, b, 4, false).unwrap();
    assert!(plain_ab.iter().all(|p| (0.0..=1.0).contains(p)));
}

#[test]
fn the_critic_reads_the_context() {
    let s = setup();
    let (ctx, c) = candidates(&s, 2);
    let g = Golden::load("tiny_pi0");
    let other = s.policy.preprocess(&g.observation(1)).unwrap();
    let ctx2 = s.policy.prefill_with(&other, true).unwrap();
    let len = 50 * 7;
    let p1 = s.critic.compare(
        &s.critic.context(&s.policy, &ctx).unwrap(),
        &c[..len],
        &c[len..],
        1,
        false,
    );
    let p2 = s.critic.compare(
        &s.critic.context(&s.policy, &ctx2).unwrap(),
        &c[..len],
        &c[len..],
        1,
        false,
    );
    assert_ne!(
        p1.unwrap(),
        p2.unwrap(),
        "another observation must change the preference"
    );
    assert_eq!(s.critic.context_builds(), 2);
}

#[test]
fn keeping_the_critic_features_leaves_the_policy_bit_identical() {
    let s = setup();
    let g = Golden::load("tiny_pi0");
    let obs = s.policy.preprocess(&g.observation(0)).unwrap();
    let noise = g.row_f32("in.noise", 0);
    let plain = s
        .policy
        .sample(&s.policy.prefill(&obs).unwrap(), &noise, 1, 10)
        .unwrap();
    let ctx = s.policy.prefill_with(&obs, true).unwrap();
    let _ = s.critic.context(&s.policy, &ctx).unwrap();
    let with = s.policy.sample(&ctx, &noise, 1, 10).unwrap();
    assert_eq!(plain, with);
}

#[test]
fn load_errors_name_the_problem() {
    let policy = Policy::load(&fixture_dir("tiny_pi0"), &LoadOptions::default()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    Critic::write_random(&policy, 32, 1, dir.path()).unwrap();
    // A critic for another base: depth does not match.
    let cfg = std::fs::read_to_string(dir.path().join("config.json")).unwrap();
    std::fs::write(
        dir.path().join("config.json"),
        cfg.replace("\"depth\": 4", "\"depth\": 5"),
    )
    .unwrap();
    let msg = Critic::load(dir.path(), &policy).err().unwrap().to_string();
    assert!(msg.contains("depth is 5") && msg.contains("has 4"), "{msg}");
    std::fs::write(dir.path().join("config.json"), &cfg).unwrap();
    // A missing tensor is named.
    let mut t = candle_core::safetensors::load(
        dir.path().join("model.safetensors"),
        &candle_core::Device::Cpu,
    )
    .unwrap();
    t.remove("layers.2.raw_attn.k.weight");
    candle_core::safetensors::save(&t, dir.path().join("model.safetensors")).unwrap();
    let msg = Critic::load(dir.path(), &policy).err().unwrap().to_string();
    assert!(
        msg.contains("layers.2.raw_attn.k.weight") && msg.contains("[32, 64]"),
        "{msg}"
    );
    // Same seed, same bytes.
    let (d1, d2) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    Critic::write_random(&policy, 32, 9, d1.path()).unwrap();
    Critic::write_random(&policy, 32, 9, d2.path()).unwrap();
    assert!(
        std::fs::read(d1.path().join("model.safetensors")).unwrap()
            == std::fs::read(d2.path().join("model.safetensors")).unwrap()
    );
}
