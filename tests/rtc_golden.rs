//! Real-time chunking (RTC) parity with LeRobot 0.6.1: every case of the fixtures'
//! `rtc_golden.safetensors` (made by `shared/tools/make_rtc_golden.py` with lerobot's own
//! RTC on the golden batch of `golden_io.safetensors`) through `Policy::sample_guided`, and
//! the rows of a case stepped together in one `euler_step` with their own guidance.

mod common;

use std::collections::HashMap;

use candle_core::{Device, Tensor};
use common::{fixture_dir, max_abs_diff, Golden};
use serde::Deserialize;
use vla_attc::model::{
    Guidance, LoadOptions, Policy, PrefixContext, RtcConfig, RtcSchedule, StepGroup,
};

const TOL: f32 = 1e-4;

#[derive(Deserialize)]
struct Case {
    case: usize,
    inference_delay: usize,
    execution_horizon: usize,
    schedule: String,
    max_guidance_weight: f32,
    left_over_len: usize,
    num_steps: usize,
}

#[derive(Deserialize)]
struct Doc {
    cases: Vec<Case>,
}

struct Fixture {
    policy: Policy,
    ctxs: Vec<PrefixContext>,
    tensors: HashMap<String, Tensor>,
    cases: Vec<Case>,
}

fn fixture(kind: &str) -> Fixture {
    let dir = fixture_dir(kind);
    let policy = Policy::load(&dir, &LoadOptions::default()).unwrap();
    let g = Golden::load(kind);
    let rows = g.get("in.noise").dim(0).unwrap();
    let ctxs = (0..rows)
        .map(|b| {
            policy
                .prefill(&policy.preprocess(&g.observation(b)).unwrap())
                .unwrap()
        })
        .collect();
    let tensors =
        candle_core::safetensors::load(dir.join("rtc_golden.safetensors"), &Device::Cpu).unwrap();
    let doc: Doc =
        serde_json::from_str(&std::fs::read_to_string(dir.join("rtc_golden.json")).unwrap())
            .unwrap();
    Fixture {
        policy,
        ctxs,
        tensors,
        cases: doc.cases,
    }
}

fn row(f: &Fixture, key: &str, b: usize) -> Vec<f32> {
    f.tensors[key]
        .get(b)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
}

fn config(c: &Case) -> RtcConfig {
    RtcConfig {
        schedule: RtcSchedule::parse(&c.schedule).unwrap(),
        inference_delay: c.inference_delay,
        execution_horizon: c.execution_horizon,
        max_guidance_weight: c.max_guidance_weight,
    }
}

fn guidance(f: &Fixture, c: &Case, b: usize) -> Guidance {
    let prev = row(f, &format!("case{}.prev", c.case), b);
    assert_eq!(prev.len(), c.left_over_len * f.policy.info().action_dim);
    f.policy
        .guidance(&prev, c.left_over_len, &config(c))
        .unwrap()
}

fn check(kind: &str) {
    let f = fixture(kind);
    assert_eq!(f.cases.len(), 5);
    let p = &f.policy;
    let mut worst = 0f32;
    for c in &f.cases {
        let mut case_worst = 0f32;
        for (b, ctx) in f.ctxs.iter().enumerate() {
            let noise = row(&f, &format!("case{}.noise", c.case), b);
            let want = row(&f, &format!("case{}.actions_norm", c.case), b);
            let g = guidance(&f, c, b);
            assert_eq!(
                g.execution_horizon(),
                c.execution_horizon.min(c.left_over_len)
            );
            let out = p
                .sample_guided(ctx, &noise, 1, c.num_steps, Some(&g))
                .unwrap();
            let e = max_abs_diff(&p.slice_actions(&out, 1), &want);
            assert!(e < TOL, "{kind} case {} row {b}: off by {e}", c.case);
            case_worst = case_worst.max(e);
            // Guidance must matter: the unguided chunk is far from the golden.
            let plain = p.sample(ctx, &noise, 1, c.num_steps).unwrap();
            let moved = max_abs_diff(&p.slice_actions(&plain, 1), &want);
            assert!(
                moved > 1e-3,
                "{kind} case {}: guidance changed nothing",
                c.case
            );
        }
        eprintln!(
            "{kind} case {} ({} d={} h={} w<={} L={} steps={}): max abs err {case_worst:.2e}",
            c.case,
            c.schedule,
            c.inference_delay,
            c.execution_horizon,
            c.max_guidance_weight,
            c.left_over_len,
            c.num_steps
        );
        worst = worst.max(case_worst);
    }
    eprintln!("{kind}: worst RTC golden error {worst:.2e}");
}

#[test]
fn pi0_rtc_matches_lerobot() {
    check("tiny_pi0");
}

#[test]
fn pi05_rtc_matches_lerobot() {
    check("tiny_pi05");
}

#[test]
fn smolvla_rtc_matches_lerobot() {
    check("tiny_smolvla");
}

/// All cases' rows as groups of one `euler_step` loop: each group has its own context,
/// guidance and step count (case 4 has 5 steps, the others 10), and there is an unguided
/// group beside them.
#[test]
fn guided_groups_stepped_together_match_lerobot() {
    for kind in ["tiny_pi0", "tiny_pi05", "tiny_smolvla"] {
        let f = fixture(kind);
        let p = &f.policy;
        let mut guides = Vec::new();
        let mut plan = Vec::new();
        for c in &f.cases {
            for b in 0..f.ctxs.len() {
                guides.push(guidance(&f, c, b));
                plan.push((c, b));
            }
        }
        let mut groups: Vec<StepGroup<'_>> = plan
            .iter()
            .zip(&guides)
            .map(|(&(c, b), g)| {
                let noise = row(&f, &format!("case{}.noise", c.case), b);
                p.step_group(&f.ctxs[b], &noise, 1, c.num_steps, Some(g))
                    .unwrap()
            })
            .collect();
        let plain_noise = row(&f, "case0.noise", 1);
        groups.push(p.step_group(&f.ctxs[1], &plain_noise, 1, 10, None).unwrap());
        let mut finished: Vec<Option<Vec<f32>>> = vec![None; groups.len()];
        let mut ids: Vec<usize> = (0..groups.len()).collect();
        while !groups.is_empty() {
            p.euler_step(&mut groups).unwrap();
            let mut keep_ids = Vec::new();
            let mut keep = Vec::new();
            for (i, g) in ids.into_iter().zip(groups) {
                if g.is_done() {
                    finished[i] = Some(g.into_actions().unwrap());
                } else {
                    keep_ids.push(i);
                    keep.push(g);
                }
            }
            ids = keep_ids;
            groups = keep;
        }
        for (i, &(c, b)) in plan.iter().enumerate() {
            let want = row(&f, &format!("case{}.actions_norm", c.case), b);
            let got = p.slice_actions(finished[i].as_ref().unwrap(), 1);
            let e = max_abs_diff(&got, &want);
            assert!(
                e < TOL,
                "{kind} case {} row {b} in a group: off by {e}",
                c.case
            );
        }
        let plain = p.sample(&f.ctxs[1], &plain_noise, 1, 10).unwrap();
        let e = max_abs_diff(finished.last().unwrap().as_ref().unwrap(), &plain);
        assert!(e < 1e-5, "{kind}: the unguided group moved by {e}");
    }
}

/// The padded form of the left-over gives the same guidance as the unpadded one.
#[test]
fn a_padded_left_over_equals_the_unpadded_one() {
    let f = fixture("tiny_pi0");
    let c = &f.cases[0];
    let info = f.policy.info();
    let prev = row(&f, "case0.prev", 0);
    let mut padded = vec![0f32; c.left_over_len * info.max_action_dim];
    for (dst, src) in padded
        .chunks_exact_mut(info.max_action_dim)
        .zip(prev.chunks_exact(info.action_dim))
    {
        dst[..info.action_dim].copy_from_slice(src);
    }
    let a = f
        .policy
        .guidance(&prev, c.left_over_len, &config(c))
        .unwrap();
    let b = f
        .policy
        .guidance(&padded, c.left_over_len, &config(c))
        .unwrap();
    let noise = row(&f, "case0.noise", 0);
    let x = f
        .policy
        .sample_guided(&f.ctxs[0], &noise, 1, 10, Some(&a))
        .unwrap();
    let y = f
        .policy
        .sample_guided(&f.ctxs[0], &noise, 1, 10, Some(&b))
        .unwrap();
    assert_eq!(x, y);
    assert_eq!(a.weights(), b.weights());
    assert!(f
        .policy
        .guidance(&prev[1..], c.left_over_len, &config(c))
        .is_err());
}
